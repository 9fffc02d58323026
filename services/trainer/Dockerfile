# Trainer worker image: CPU build of torch, Minigrid, the trainer (and the planner package,
# whose rule backend the trainer can also run in-process).
# Build from the repository root: docker build -f services/trainer/Dockerfile .
FROM python:3.11-slim

ENV PYTHONDONTWRITEBYTECODE=1 \
    PYTHONUNBUFFERED=1 \
    PIP_NO_CACHE_DIR=1 \
    PIP_DISABLE_PIP_VERSION_CHECK=1

# torch first and from the CPU index: a plain `pip install torch` would pull the CUDA build
# (several GB). Its own layer, so code changes do not re-download it.
RUN pip install torch==2.13.0 --index-url https://download.pytorch.org/whl/cpu

WORKDIR /app
COPY shared/ shared/
COPY services/planner/ services/planner/
COPY services/trainer/ services/trainer/
# The trainer pins torch==2.13.0, which the +cpu build already satisfies: nothing more is fetched.
RUN pip install ./shared ./services/planner ./services/trainer

RUN useradd --create-home --uid 10001 lgrl && mkdir -p /runs && chown lgrl:lgrl /runs
USER lgrl
VOLUME ["/runs"]

# docker-compose.yml gives the worker command (one run dir per replica); alone, the image
# shows its commands.
CMD ["lgrl-trainer", "--help"]
