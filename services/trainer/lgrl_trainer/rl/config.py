"""The trainer's settings: one dataclass per concern, parsed once from the command line.

Defaults are the paper's (Yang, Liu, Li 2025: lr 1e-4, batch 256, gamma 0.99, lambda 0.95,
clip 0.2) and rl-starter-files' model sizes; derived sizes (frames per update, minibatches)
are computed once in `TrainConfig.__post_init__`, never again.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, field
from typing import Literal

Method = Literal["base", "reasoning-only", "lgrl", "no-guidance"]
METHODS: tuple[str, ...] = ("base", "reasoning-only", "lgrl", "no-guidance")

# Short names of the paper's curriculum stages and tasks; `--env` and `--curriculum` accept
# either these or full gymnasium ids.
ENV_ALIASES: dict[str, str] = {
    "GoToDoor": "MiniGrid-GoToDoor-5x5-v0",
    "GoToObject": "MiniGrid-GoToObject-6x6-N2-v0",
    "KeyCorridorS3R1": "MiniGrid-KeyCorridorS3R1-v0",
    "KeyCorridorS3R2": "MiniGrid-KeyCorridorS3R2-v0",
    "KeyCorridorS3R3": "MiniGrid-KeyCorridorS3R3-v0",
    "KeyCorridorS4R3": "MiniGrid-KeyCorridorS4R3-v0",
    "KeyCorridorS5R3": "MiniGrid-KeyCorridorS5R3-v0",
    "KeyCorridorS6R3": "MiniGrid-KeyCorridorS6R3-v0",
    "UnlockPickup": "MiniGrid-UnlockPickup-v0",
    "DoorKey5x5": "MiniGrid-DoorKey-5x5-v0",
    "GoToObj": "BabyAI-GoToObj-v0",
}
# GoToObject's other registered room (8x8, two objects), which the mixed-goto8x8 protocol and its
# diagnosis runs play in place of the curriculum's 6x6 one.
GOTO_OBJECT_8X8 = "MiniGrid-GoToObject-8x8-N2-v0"


# The envs of the grounding issue's scripted check (`make scripted-eval`, tests/trainer/test_scripted_eval.py).
GROUNDING_ENVS: tuple[str, ...] = (
    "MiniGrid-GoToDoor-8x8-v0",
    "MiniGrid-GoToObject-8x8-N2-v0",
    "BabyAI-GoToObj-v0",
    "MiniGrid-KeyCorridorS3R1-v0",
    "MiniGrid-KeyCorridorS3R2-v0",
    "MiniGrid-KeyCorridorS3R3-v0",
    "MiniGrid-KeyCorridorS4R3-v0",
    "MiniGrid-KeyCorridorS5R3-v0",
    "MiniGrid-KeyCorridorS6R3-v0",
    "MiniGrid-UnlockPickup-v0",
    "MiniGrid-BlockedUnlockPickup-v0",
    "MiniGrid-DoorKey-8x8-v0",
    "MiniGrid-Unlock-v0",
)


def resolve_env_id(name: str) -> str:
    """Full gymnasium id of a short name from ENV_ALIASES; full ids pass through."""
    return ENV_ALIASES.get(name.strip(), name.strip())


def uses_subgoals(method: str) -> bool:
    """Methods that ask the planner (lgrl and no-guidance for the reward, reasoning-only for the text)."""
    return method in ("reasoning-only", "lgrl", "no-guidance")


def policy_sees_subgoal(method: str) -> bool:
    return method in ("reasoning-only", "lgrl")


def uses_lgrl_reward(method: str) -> bool:
    return method in ("lgrl", "no-guidance")


def check_curriculum_numbers(threshold: float, window: int, stage_frames: int) -> None:
    """The curriculum's settings. TrainConfig checks them before a run dir is written (so a bad
    value refuses the run instead of leaving a run.json behind), and Curriculum checks them again."""
    if not 0.0 < threshold <= 1.0:
        raise ValueError(f"curriculum threshold must be in (0, 1], got {threshold}")
    if window < 1:
        raise ValueError(f"curriculum window must be >= 1, got {window}")
    if stage_frames < 0:
        raise ValueError(f"curriculum stage frames must be >= 0 (0: no budget per stage), got {stage_frames}")


LR_SCHEDULES = ("constant", "linear")
REHEARSAL_WEIGHTINGS = ("even", "deficit")
REHEARSAL_CLOSED = ("none", "distill")


def check_rehearsal(share: float, stages: int, weighting: str = "even") -> None:
    """The rehearsal share needs a curriculum, and leaves the current stage at least some slots."""
    if not 0.0 <= share < 1.0:
        raise ValueError(f"curriculum rehearsal share must be in [0, 1), got {share}")
    if share > 0 and stages < 2:
        raise ValueError("--curriculum-rehearsal needs a --curriculum of at least two stages")
    if weighting not in REHEARSAL_WEIGHTINGS:
        raise ValueError(f"curriculum rehearsal weighting must be one of {', '.join(REHEARSAL_WEIGHTINGS)}, got {weighting!r}")
    if weighting != "even" and share == 0:
        raise ValueError(f"--curriculum-rehearsal-weighting {weighting} needs a --curriculum-rehearsal share above 0")


@dataclass
class ModelConfig:
    """Sizes of the actor-critic (rl-starter-files' defaults, which the paper builds on)."""

    word_embedding: int = 32
    """size of a word embedding."""
    text_hidden: int = 128
    """hidden size of the text GRU."""
    image_embedding: int = 64
    """output channels of the ConvNet (its flattened output for a 7x7 view)."""
    memory_hidden: int = 64
    """hidden size of the LSTM memory; the memory vector is (h, c), twice this."""
    head_hidden: int = 64
    """hidden layer of the actor and critic heads."""
    max_text_tokens: int = 24
    """token ids per observation (mission and subgoal together), padded with PAD_ID."""
    text_layout: str = "split"
    """`split`: mission and subgoal each read by the GRU, states concatenated; `joint`: one
    sentence, one state (runs made before `split`). See lgrl_trainer.rl.text_layout."""
    text_fusion: str = "concat"
    """`concat` (the paper's) or `film`: see lgrl_trainer.rl.model.TEXT_FUSIONS."""
    vocab_size: int = 0
    """set from lgrl_shared.vocab at build time."""
    num_actions: int = 7


def check_entropy_by_env(by_env: dict[str, float], envs: list[str]) -> dict[str, float]:
    """`entropy_coef_env` with its names resolved to env ids; ValueError for an env the run does
    not play or a negative coefficient."""
    resolved = {resolve_env_id(name): float(coef) for name, coef in by_env.items()}
    unknown = [e for e in resolved if e not in envs]
    if unknown:
        raise ValueError(f"--entropy-coef-env names {', '.join(unknown)}, which this run does not play "
                         f"(its envs: {', '.join(dict.fromkeys(envs))})")
    negative = {e: c for e, c in resolved.items() if c < 0}
    if negative:
        raise ValueError(f"--entropy-coef-env coefficients must be >= 0, got {negative}")
    return resolved


@dataclass
class PPOConfig:
    """PPO with GAE; the paper's values as defaults."""

    lr: float = 1e-4
    lr_schedule: str = "constant"
    """"constant" (the paper's), or "linear": lr (1 - frames / frame budget), down to 0 at the
    budget (CleanRL's anneal_lr). PPO.lr_at gives the value."""
    gamma: float = 0.99
    gae_lambda: float = 0.95
    clip: float = 0.2
    epochs: int = 4
    batch_size: int = 256
    """frames per minibatch (a multiple of recurrence)."""
    recurrence: int = 4
    """truncated-BPTT length: minibatches are chunks of this many consecutive steps of one env."""
    entropy_coef: float = 0.01
    entropy_coef_env: dict[str, float] = field(default_factory=dict)
    """env id -> the entropy coefficient of that env's samples, in place of `entropy_coef`. A task
    whose episodes end on a wrong `done` or `toggle` (the GoTo envs) wants a peaked policy, one
    that has to find a door's `toggle` by trying (KeyCorridor) wants exploration
    (results/keycorridor/diagnosis.md)."""
    value_coef: float = 0.5
    max_grad_norm: float = 0.5
    adam_eps: float = 1e-8
    norm_adv: bool = True
    """normalise advantages per minibatch (CleanRL); speeds learning at lr 1e-4."""


@dataclass
class TrainConfig:
    envs: list[str] = field(default_factory=lambda: ["MiniGrid-DoorKey-5x5-v0"])
    env_weights: list[float] = field(default_factory=list)
    curriculum: list[str] = field(default_factory=list)
    curriculum_threshold: float = 0.9
    """rolling success rate that promotes to the next curriculum stage."""
    curriculum_final_threshold: float | None = None
    """rolling success rate on the last stage that ends the run (None: curriculum_threshold)."""
    curriculum_train_on: bool = False
    """the curriculum's end does not end the run: the last stage trains on to `frames`."""
    curriculum_window: int = 200
    """episodes in the rolling success window of the curriculum and of the logged success rate."""
    curriculum_stage_frames: int = 0
    """frames after which a stage is promoted even below the threshold (0: never; the last
    stage is never left)."""
    curriculum_rehearsal: float = 0.0
    """share of the vector slots that keep playing the earlier stages after a promotion, spread
    evenly over them (0: every slot plays the current stage). Without it the agent forgets a
    stage once it leaves it: the GoTo stages end on `done`, which no KeyCorridor stage uses."""
    curriculum_rehearsal_after: float = 0.0
    """the rolling success a stage must reach before rehearsal takes slots from it (0: at once).
    Until then every slot plays the new stage: the GoTo stages end an episode on `toggle` with
    nothing, so their rehearsal can keep `toggle` from ever being tried on S3R1, which needs it."""
    curriculum_rehearsal_after_frames: int = 0
    """the most frames a stage waits for curriculum_rehearsal_after: rehearsal opens after this many
    frames on the stage even below the rate (0: it waits the whole stage). A stage that never pays
    the rate (the larger KeyCorridors) would otherwise keep the stages left without a reward
    signal from them for all its frames, and they slip under their teachers' KL alone."""
    curriculum_rehearsal_closed: str = "none"
    """what the rehearsal slots do on a stage before it reaches curriculum_rehearsal_after: "none"
    (there are none: every slot plays the new stage), or "distill": they play the stages left, and
    their frames carry the stage teachers' KL only, no PPO terms. The left stages are then held
    by their teachers without a reward signal from them, which is what kept `toggle` from being
    tried on S3R1."""
    curriculum_rehearsal_weighting: str = "even"
    """how the rehearsal slots are shared among the stages left: "even", or "deficit": in
    proportion to how far each stage's rolling success is below the threshold, re-weighed as the
    run goes (lgrl_trainer.runs.curriculum.deficit_weights)."""
    curriculum_distill: float = 0.0
    """weight of the stage teachers' KL on rehearsal frames (0: off): at each promotion the policy
    is frozen as the left stage's teacher, and the update pulls the policy towards it on that
    stage's rehearsal episodes (lgrl_trainer.rl.distill). Needs a rehearsal share."""
    method: Method = "base"
    subgoals: Literal["full", "partial"] = "full"
    door_subgoals: Literal["goal", "all"] = "goal"
    """the rule planner's closed doors on the way as subgoals of their own: on the way to a goal
    square only (the paper runs), or on every mission (lgrl_planner.backends.rule). It sets the
    in-process LocalPlanner; a planner service's own setting (LGRL_PLANNER_RULE_DOOR_SUBGOALS)
    must match it."""
    approach_subgoals: bool = False
    """the rule planner's "go to X" before each "pick up X" the agent does not face (the planner
    service's LGRL_PLANNER_RULE_APPROACH_SUBGOALS must match it)."""
    distance_shaping: float = 0.0
    """coef of the LGRL reward's potential-based term for each action's progress towards the
    subgoal's object, gamma * Phi(s') - Phi(s) with Phi = -coef * (actions left to face it);
    0 (the paper's reward) leaves it out. lgrl_trainer.grounding.shaping."""
    noop_penalty: float = 0.0
    """cost added to the LGRL reward for each action that changes nothing (a step into a wall,
    a toggle facing a ball); 0 (the paper's reward) leaves it out. lgrl_trainer.grounding.noop."""
    frames: int = 300_000
    num_envs: int = 64
    """envs stepped in one flat loop; 64 amortises each batched inference over many env steps."""
    rollout_len: int = 32
    """steps per env per update; frames per update = num_envs * rollout_len (2,048 by default, as
    rl-starter-files' 16 x 128, with the same 8 minibatches x 4 epochs per update)."""
    seed: int = 1
    run_dir: str = "runs/default"
    init_from: str | None = None
    """a run directory whose checkpoint's weights this run starts from (a published agent will do),
    with a fresh optimizer and its own counters: a run of its own, e.g. a further phase of training
    under other settings. The model's architecture must be the source run's."""
    planner_url: str | None = None
    planner_deadline_s: float = 120.0
    """how long the trainer keeps retrying an unreachable planner before it checkpoints and exits."""
    planner_sync: bool = False
    """wait for every planner answer before the next step (the path before planning went off the
    critical path); otherwise lgrl_trainer.rl.slot_planning's rules, with the three settings below."""
    planner_wait_ms: float = 50.0
    """how long a vector step waits for its answers while the planner's round trips fit in it."""
    planner_max_in_flight: int = 8
    """planner batches in flight at once per collector."""
    planner_max_lag_s: float = 10.0
    """a planner request unanswered this long pauses collection until the answers come."""
    save_every: int = 10
    """checkpoint every this many updates."""
    target_success: float | None = None
    """stop once the rolling success rate reaches this (with at least `curriculum_window` episodes)."""
    concurrent: bool = True
    """collect the next rollout in a subprocess while the learner updates on the last one."""
    threads: int = 1
    """torch threads per process."""
    parallel_branches: bool = False
    """the PPO update runs the text branch on a second thread (lgrl_trainer.rl.ppo): same gradients.
    Off by default: since the split text layout made the text branch cheap, the thread mostly
    competes with the collector for the second core (docs/performance.md, seven bench pairs)."""
    model: ModelConfig = field(default_factory=ModelConfig)
    ppo: PPOConfig = field(default_factory=PPOConfig)

    frames_per_update: int = 0
    num_updates: int = 0

    def __post_init__(self) -> None:
        if self.method not in METHODS:
            raise ValueError(f"unknown method {self.method!r}; use one of {', '.join(METHODS)}")
        self.envs = [resolve_env_id(e) for e in self.envs]
        self.curriculum = [resolve_env_id(e) for e in self.curriculum]
        if self.env_weights and len(self.env_weights) != len(self.envs):
            raise ValueError(f"--env-weights has {len(self.env_weights)} values for {len(self.envs)} envs")
        check_curriculum_numbers(self.curriculum_threshold, self.curriculum_window, self.curriculum_stage_frames)
        if self.curriculum_final_threshold is not None:
            check_curriculum_numbers(self.curriculum_final_threshold, self.curriculum_window, self.curriculum_stage_frames)
        check_rehearsal(self.curriculum_rehearsal, len(self.curriculum), self.curriculum_rehearsal_weighting)
        if not 0.0 <= self.curriculum_rehearsal_after <= 1.0 or (self.curriculum_rehearsal_after and not self.curriculum_rehearsal):
            raise ValueError(f"--curriculum-rehearsal-after must be a success rate in [0, 1] and needs a "
                             f"--curriculum-rehearsal share; got {self.curriculum_rehearsal_after:g} with share "
                             f"{self.curriculum_rehearsal:g}")
        if self.curriculum_rehearsal_after_frames < 0 or (self.curriculum_rehearsal_after_frames and not self.curriculum_rehearsal_after):
            raise ValueError(f"--curriculum-rehearsal-after-frames must be >= 0 and needs --curriculum-rehearsal-after RATE "
                             f"(the rate it caps the wait for); got {self.curriculum_rehearsal_after_frames} frames with RATE "
                             f"{self.curriculum_rehearsal_after:g}")
        if self.curriculum_rehearsal_closed not in REHEARSAL_CLOSED:
            raise ValueError(f"--curriculum-rehearsal-closed must be one of {', '.join(REHEARSAL_CLOSED)}, "
                             f"got {self.curriculum_rehearsal_closed!r}")
        if self.curriculum_rehearsal_closed == "distill" and not (self.curriculum_rehearsal_after and self.curriculum_distill):
            raise ValueError("--curriculum-rehearsal-closed distill needs --curriculum-rehearsal-after RATE (rehearsal "
                             "is closed only until then) and --curriculum-distill COEF (the teachers whose KL those "
                             f"frames carry); got RATE {self.curriculum_rehearsal_after:g}, COEF {self.curriculum_distill:g}")
        if self.curriculum_distill < 0 or (self.curriculum_distill and not self.curriculum_rehearsal):
            raise ValueError(f"--curriculum-distill must be >= 0 and needs a --curriculum-rehearsal share (the teachers "
                             f"act on rehearsal episodes); got {self.curriculum_distill:g} with share {self.curriculum_rehearsal:g}")
        if self.ppo.lr_schedule not in LR_SCHEDULES:
            raise ValueError(f"--lr-schedule must be one of {', '.join(LR_SCHEDULES)}, got {self.ppo.lr_schedule!r}")
        for flag, value in (("--distance-shaping", self.distance_shaping), ("--noop-penalty", self.noop_penalty)):
            if value < 0 or (value and not uses_lgrl_reward(self.method)):
                raise ValueError(f"{flag} must be >= 0, and it is a term of the LGRL reward: methods lgrl and "
                                 f"no-guidance only; got {value:g} with method {self.method}")
        self.ppo.entropy_coef_env = check_entropy_by_env(self.ppo.entropy_coef_env, [*self.envs, *self.curriculum])
        if self.planner_wait_ms < 0 or self.planner_max_in_flight < 1 or self.planner_max_lag_s <= 0:
            raise ValueError(f"--planner-wait-ms must be >= 0, --planner-max-in-flight >= 1 and --planner-max-lag > 0; got "
                             f"{self.planner_wait_ms:g}, {self.planner_max_in_flight}, {self.planner_max_lag_s:g}")
        from lgrl_trainer.rl.text_layout import TextLayout

        TextLayout(self.model.text_layout, self.model.max_text_tokens)  # raises on a bad layout or length
        if self.parallel_branches and self.model.text_fusion == "film":
            raise ValueError("--parallel-branches needs independent text and image branches; --text-fusion film joins them")
        if self.rollout_len % self.ppo.recurrence:
            raise ValueError(f"rollout_len {self.rollout_len} is not a multiple of recurrence {self.ppo.recurrence}")
        if self.ppo.batch_size % self.ppo.recurrence:
            raise ValueError(f"batch_size {self.ppo.batch_size} is not a multiple of recurrence {self.ppo.recurrence}")
        self.frames_per_update = self.num_envs * self.rollout_len
        if self.frames_per_update % self.ppo.batch_size:
            raise ValueError(
                f"frames per update {self.frames_per_update} (num_envs x rollout_len) is not a multiple of batch {self.ppo.batch_size}"
            )
        self.num_updates = -(-self.frames // self.frames_per_update)

    def to_dict(self) -> dict:
        return asdict(self)
