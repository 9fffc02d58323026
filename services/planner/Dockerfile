# Planner service image: FastAPI + rule/LLM backends, no torch, no minigrid.
# Build from the repository root: docker build -f services/planner/Dockerfile .
FROM python:3.11-slim

ENV PYTHONDONTWRITEBYTECODE=1 \
    PYTHONUNBUFFERED=1 \
    PIP_NO_CACHE_DIR=1 \
    PIP_DISABLE_PIP_VERSION_CHECK=1

WORKDIR /app
COPY shared/ shared/
COPY services/planner/ services/planner/
# One pip call, so the planner's "lgrl-shared" dependency resolves to ./shared, not to an index.
RUN pip install ./shared ./services/planner

# The service runs unprivileged; /data is its named volume (cache + trace store), created here
# so that a fresh volume starts owned by that user.
RUN useradd --create-home --uid 10001 lgrl && mkdir -p /data && chown lgrl:lgrl /data
USER lgrl
VOLUME ["/data"]
EXPOSE 8000

# /readyz says the cache and the trace store are usable; python's urllib, so no curl is needed.
HEALTHCHECK --interval=10s --timeout=5s --start-period=10s --retries=5 \
  CMD ["python", "-c", "import sys, urllib.request; sys.exit(0 if urllib.request.urlopen('http://127.0.0.1:8000/readyz', timeout=4).status == 200 else 1)"]

CMD ["lgrl-planner", "serve", "--host", "0.0.0.0", "--port", "8000", "--data-dir", "/data"]
