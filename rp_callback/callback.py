"""SB3 glue: moves data between the env loop, the window buffer, the gate, the queue and the reward model."""

from __future__ import annotations

import copy
import json
import os
import time
import types
import warnings
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
from stable_baselines3.common.callbacks import BaseCallback
from stable_baselines3.common.off_policy_algorithm import OffPolicyAlgorithm

from rp_callback.capture import CaptureMode, RenderCapture, env_spec
from rp_callback.checkpoint import load_env_rewards, load_terminal_next
from rp_callback.config import FeedbackConfig
from rp_callback.examples import EXAMPLES_LABELLER, LabelExample
from rp_callback.explore import NoveltyBonus
from rp_callback.fit_worker import FitWorker, Result, fit_job
from rp_callback.labellers import fit_figures, logger_figures, record_fit_figures
from rp_callback.potential_map import potential_grid
from rp_callback.queue import AlreadyLabelledError, FeedbackQueue, RunExistsError
from rp_callback.repeats import RepeatPicker, ScorePairs, open_digests
from rp_callback.replay import shape_replay_buffer
from rp_callback.reward_net import RewardModel, check_spaces, image_layout, space_to_dict
from rp_callback.scoring import Scorer, score_pending
from rp_callback.trainer import LabelSet, fit_reward_model
from rp_callback.uncertainty import UncertaintyGate
from rp_callback.window import Window, WindowBuffer, real_next_obs, stack_windows, terminated_flags


def _env_id(venv: Any) -> str:
    """The gymnasium id of the first sub-env (the web page picks its renderer by it), or "" if unknown."""
    try:
        spec = venv.get_attr("spec", [0])[0]
    except (AttributeError, IndexError):
        return ""
    return str(getattr(spec, "id", "") or "")


RELABEL_EVERY = 64  # off-policy: steps between shaping the newest stored transitions in one batch
COUNTERS = (
    "windows_seen",
    "windows_queued",
    "duplicates_dropped",
    "nonfinite_dropped",
    "fits",
    "agent_resets",
)
TRUTH_RESERVOIR = 500  # windows with a truth kept (a uniform sample of all seen) for rp_truth_corr_all
TerminalNext = dict[int, tuple[np.ndarray, np.ndarray]]  # replay slot -> (dones (n_envs,), next obs)


class RolloutRecord:
    """The (obs, action, next_obs, ended) of each step of an on-policy rollout, indexed like SB3's rollout
    buffer (ended, int8: 0 the episode goes on or was truncated by a time limit, 1 it terminated, 2 it
    terminated in success, ``info["is_success"]``, recorded with ``success_top`` only)."""

    def __init__(self, size: int) -> None:
        self.size = size
        self.arrays: list[np.ndarray] = []

    def record(
        self, pos: int, obs: np.ndarray, actions: np.ndarray, next_obs: np.ndarray, terminated: np.ndarray
    ) -> None:
        if not self.arrays:
            self.arrays = [
                np.zeros((self.size, *x.shape), dtype=x.dtype) for x in (obs, actions, next_obs, terminated)
            ]
        o, a, x, t = self.arrays
        o[pos], a[pos], x[pos], t[pos] = obs, actions, next_obs, terminated

    def get(self, n: int) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """The first ``n`` steps, flattened env by env to (n_envs * n, ...): each env's steps consecutive."""
        o, a, x, t = (arr[:n].swapaxes(0, 1).reshape(-1, *arr.shape[2:]) for arr in self.arrays)
        return o, a, x, t


class TrajectoryFeedbackCallback(BaseCallback):
    """Learns a reward from 1..10 scores of short windows while an SB3 agent trains, and pays it to the agent.

    The learner sees ``r_env + reward_scale * r_hat / sigma``. For on-policy algorithms (PPO) the whole
    rollout is shaped in one batch when it is complete, just before SB3 computes its returns and advantages,
    added to the stored rewards (so SB3's time-out bootstrap is kept, never overwritten). For
    off-policy algorithms (SAC, DQN) the newest stored transitions are shaped every 64 steps in one batch and
    the whole replay buffer is re-shaped after every reward-model update.

    Args:
        db: path of the SQLite queue (created if missing), or an open ``FeedbackQueue``. None only with a
            frozen ``reward_model`` (offline mode: nothing is collected).
        scorer: a simulated scorer that labels queued windows in-process, or None for people (the web page).
        window_len: steps per window.
        ensemble_size: members of the reward ensemble.
        label_budget: most labels asked over the run (None: unlimited, threshold gate).
        truth_key: info key of the per-step truth; required by a simulated scorer, optional otherwise.
        reward_model: a model (or a path to one) to start from; frozen unless ``train_reward_model=True``.
        train_reward_model: whether to collect windows and retrain (default: True unless a model is given).
        run_name: the run's name in the queue. A fresh run (``resume=False``) refuses a name the queue
            already holds; several trainers may write into one run with ``resume=True``, sharing its budget.
        checkpoint_path: where the model is saved after each fit (default: ``rp.pt`` beside the db file); a
            fresh run refuses to overwrite an existing file.
        resume: continue run ``run_name`` (or start it if the queue does not hold it yet) from its run
            directory (the db's folder, ``rp_callback.checkpoint``): the reward model from
            ``checkpoint_path`` when it exists, every stored label, the spent budget, and for off-policy
            agents the env's own rewards saved with the latest agent checkpoint (load the agent itself with
            ``rp_callback.checkpoint.load_agent``). The run's window length, env and spaces must match.
        config: a full ``FeedbackConfig``; keyword ``options`` override its fields (and ``RewardNetConfig``'s).
        task: one line telling a labeller what good behaviour is in this run; stored with the run, shown on
            the page above the score buttons (or ``FeedbackConfig.task``; its ``rubric`` is shown beside it).
        examples: windows a first-time labeller sees, each with the score it deserves under the rubric and
            why (``rp_callback.examples``); stored with the run.
        capture: what is recorded so the page can redraw a window where the env puts no
            ``info["render_state"]`` (``rp_callback.capture``): ``"state"`` MuJoCo and classic-control states,
            ``"frames"`` also small frames of other envs made with ``render_mode="rgb_array"``, ``"off"`` nothing.
        context_steps: render states of up to this many steps before each window go with it; the page shows
            them faded before the window.
    """

    def __init__(
        self,
        db: str | Path | FeedbackQueue | None = "runs/feedback.sqlite",
        scorer: Scorer | None = None,
        window_len: int = 10,
        ensemble_size: int = 5,
        label_budget: int | None = 200,
        truth_key: str | None = "dense_reward",
        reward_model: RewardModel | str | Path | None = None,
        train_reward_model: bool | None = None,
        run_name: str = "run",
        checkpoint_path: str | Path | None = None,
        config: FeedbackConfig | None = None,
        resume: bool = False,
        verbose: int = 0,
        task: str | None = None,
        examples: Sequence[LabelExample] = (),
        capture: CaptureMode = "state",
        context_steps: int = 0,
        **options: Any,
    ) -> None:
        super().__init__(verbose)
        if capture not in ("state", "frames", "off"):
            raise ValueError(f"capture must be 'state', 'frames' or 'off', got {capture!r}")
        if context_steps < 0:
            raise ValueError(f"context_steps must be >= 0, got {context_steps}")
        self.task, self.capture_mode, self.context_steps = task, capture, context_steps
        self.examples = tuple(examples)
        self.config = (config or FeedbackConfig()).with_overrides(
            window_len=window_len,
            label_budget=label_budget,
            truth_key=truth_key,
            ensemble_size=ensemble_size,
            **options,
        )
        if isinstance(reward_model, (str, Path)):
            reward_model = RewardModel.load(reward_model)
        self.reward_model: RewardModel | None = reward_model
        self.train_reward_model = reward_model is None if train_reward_model is None else train_reward_model
        if scorer is not None and self.config.truth_key is None:
            raise ValueError(
                "a simulated scorer needs truth_key: the info key where the env puts its per-step truth"
            )
        if self.config.fit_examples:
            self._check_fit_examples()
        self.scorer = scorer
        self.run_name = run_name
        self.queue = self._open_queue(db)
        if checkpoint_path is None and self.queue is not None:
            if self.queue.path is None and self.train_reward_model:
                raise ValueError(
                    f"db={self.queue.where!r} is a database server, so there is no folder to save the reward "
                    "model beside: pass checkpoint_path=... (a file of this run's own)"
                )
            checkpoint_path = None if self.queue.path is None else self.queue.path.parent / "rp.pt"
        self.checkpoint_path = None if checkpoint_path is None else Path(checkpoint_path)
        self.resume = resume
        if resume and self.reward_model is None and self.checkpoint_path and self.checkpoint_path.is_file():
            self.reward_model = RewardModel.load(self.checkpoint_path)  # refit once the labels are read
        if self.queue is not None and self.train_reward_model and not resume:
            self._refuse_a_used_run()
        self.rng = np.random.default_rng(self.config.seed)
        self.labels = LabelSet(self.config.net.val_fraction, self.config.seed)
        self._label_window_ids: list[int] = []  # the queue's id of each window in ``labels``, in its order
        # The latest value of every figure a sync logged (feedback/*), the run's counters among them.
        self.figures: dict[str, float] = dict.fromkeys(COUNTERS, 0.0)
        self._candidates: list[Window] = []
        self._asked: set[str] = set()  # digests of the windows this run has queued: none is asked twice
        # repeat_fraction: labelled windows shown again (rp_callback.repeats), and every label read as (digest,
        # labeller, score), whose pairs on one window give the agreement figures
        self.repeats = RepeatPicker(
            self.config.repeat_fraction, self.config.seed, self.config.repeat_min_delay
        )
        self._scored: list[tuple[str, str, float]] = []
        self._agreement: dict[str, float] = {}
        self._labeller_agreement: dict[str, float] = {}  # each labeller's, logged beside their fit figures
        self._reservoir: list[Window] = []  # a uniform sample of every window seen that has a truth
        self._reservoir_rng = np.random.default_rng([self.config.seed, 0xD1A6])  # its own stream
        self._truth_seen = 0
        self._run_id: int | None = None  # the run's id in the queue, once the first learn() opened it
        self._last_label_id = 0
        self._labels_at_fit = 0
        self._last_sync = 0
        self._truth_checked = False
        self._corr_due = True
        self._env_rewards = np.zeros(0, dtype=np.float32)  # off-policy: the env's own reward per buffer slot
        # off-policy with optimize_memory_usage: the real next obs of each slot where an episode ended
        self._terminal_next: TerminalNext | None = None
        self.background_fit = False  # config.background_fit, once a fit process is up
        self._worker: FitWorker | None = None  # background_fit: the child process that fits
        self._fit: dict[str, np.ndarray] | None = None  # the labelled batch of the fit in progress
        self._phi_top = 0.0  # potential_discount: the highest paid Phi on labelled states, set after each fit
        self._held_fit: Result | None = None  # fit_overlap: a fit done inline, held until its join
        self._rollouts = 0  # on-policy: rollouts shaped so far
        self._fit_started = 0  # ... how many had been when the fit in progress started (fit_overlap)
        self._reset_pending = False  # reset_agent, on-policy: re-initialise at the next rollout's start
        self._fit_figures: dict[str, float] = {}
        # On-policy: the rollout buffer whose returns are computed after shaping, and the step count at which
        # the last rollout was shaped (a rollout is shaped once, whichever path reaches it first).
        self._hooked_buffer: Any = None
        self._shaped_at = -1
        self._raw_obs: np.ndarray | None = None  # on-policy under VecNormalize: the raw pre-step obs

    def _refuse_a_used_run(self) -> None:
        """A fresh run never continues another run's labels and budget, nor overwrites its reward model."""
        assert self.queue is not None
        row = self.queue.run(self.run_name)
        if row is not None:
            raise ValueError(
                f"{self.queue.where} already holds a run named {self.run_name!r} ({row.asked} windows queued): "
                f"pass resume=True to continue it, or a new run_name=... (or another db) to start a fresh run"
            )
        if self.checkpoint_path is not None and self.checkpoint_path.exists():
            raise ValueError(
                f"{self.checkpoint_path} already holds a reward model, which this fresh run would overwrite: "
                "pass resume=True to continue the run that wrote it, or checkpoint_path=... for this run"
            )

    def _open_queue(self, db: str | Path | FeedbackQueue | None) -> FeedbackQueue | None:
        if db is None:
            if self.train_reward_model:
                raise ValueError("db=None is only for a frozen reward_model; pass a path for the label queue")
            return None
        if isinstance(db, (str, Path)):
            return FeedbackQueue(db)
        return db

    @property
    def env_rewards(self) -> np.ndarray:
        """Off-policy: the env's own reward of every replay-buffer slot (what re-shaping adds r_hat to)."""
        return self._env_rewards

    @property
    def run_id(self) -> int:
        """The run's id in the queue (opened by the first ``learn()``)."""
        if self._run_id is None:
            raise RuntimeError("the callback has no run yet: it opens one when learn() starts with it")
        return self._run_id

    @property
    def terminal_next(self) -> TerminalNext | None:
        """Off-policy with ``optimize_memory_usage``: the real next obs of each slot where an episode ended."""
        return self._terminal_next

    # --- SB3 hooks -----------------------------------------------------------------------------------------
    def _init_callback(self) -> None:
        check_spaces(self.model.observation_space, self.model.action_space, self.config.net.trunk)
        n_envs = self.training_env.num_envs
        if self.reward_model is not None:
            self._check_model_spaces(self.reward_model)
        if self.reward_model is None:
            self.reward_model = RewardModel(
                self.model.observation_space,  # type: ignore[arg-type]
                self.model.action_space,  # type: ignore[arg-type]
                self.config.net,
                seed=self.config.seed,
                window_len=self.config.window_len,
            )
        self.off_policy = isinstance(self.model, OffPolicyAlgorithm)
        self.sync_every = self.config.sync_every or (1000 if self.off_policy else 1)
        # Under VecNormalize the reward model sees raw observations, as a person and a replay buffer do.
        self._vec_normalize = self.model.get_vec_normalize_env()
        if self.off_policy:
            self._init_replay_shaping()
        else:
            self._rollout = RolloutRecord(self.model.rollout_buffer.buffer_size)  # type: ignore[attr-defined]
        if self.config.explore > 0 and self.off_policy:
            raise ValueError(
                "explore (the state-novelty bonus) is for on-policy agents (PPO, A2C), whose rollout it is "
                f"computed over; {type(self.model).__name__} is off-policy: set explore=0"
            )
        if self.config.explore > 0 and image_layout(self.model.observation_space) is not None:
            raise ValueError(
                "explore (the state-novelty bonus) measures how far apart raw observations are, which says "
                "little about pixels and costs a distance over every pixel pair of the rollout; set explore=0 "
                "for image observations"
            )
        self._novelty = NoveltyBonus(self.config.explore, self.config.explore_horizon, self.config.explore_k)
        needs_top = {  # options that measure Phi from its top on this run's labels, over an on-policy rollout
            "potential_discount": "pays gamma * Phi(s') - Phi(s) over an on-policy rollout, with Phi measured "
            "from its top on the labels this run fits",
            "success_top": "pays a step that ends its episode in success (info['is_success']) up to the highest "
            "Phi on the labels this run fits, over an on-policy rollout",
        }
        for option, what in needs_top.items():
            if getattr(self.config, option) and (
                self.off_policy or not self.train_reward_model or self.reward_model.config.form != "potential"
            ):
                raise ValueError(
                    f"{option} {what}: it needs a potential-form model (form='potential'), an on-policy agent "
                    f"(PPO, A2C) and a reward model being trained; set {option}=False "
                    f"(here: {type(self.model).__name__}, form={self.reward_model.config.form!r}, "
                    f"train_reward_model={self.train_reward_model})"
                )
        if self.config.reward_fade and self.off_policy:
            raise ValueError(
                "reward_fade lowers the learned reward of each new on-policy rollout (PPO, A2C); an off-policy "
                f"agent's replay buffer would hold rewards of every scale at once. {type(self.model).__name__} is "
                "off-policy: set reward_fade=0"
            )
        if self.config.fit_overlap and self.off_policy:
            raise ValueError(
                "fit_overlap counts rollouts of an on-policy agent (PPO, A2C); "
                f"{type(self.model).__name__} is off-policy: set fit_overlap=0"
            )
        if self.config.reset_agent and not self.train_reward_model:
            raise ValueError(
                "reset_agent re-initialises the agent once the reward model it is learning is finished; a "
                "frozen model never changes, so there is nothing to wait for: drop reset_agent=True"
            )
        if not self.train_reward_model:
            return
        self.buffer = WindowBuffer(
            n_envs,
            self.config.window_len,
            self.config.short_windows,
            self.config.min_window_len,
            context=self.context_steps,
        )
        self.capture = RenderCapture(self.training_env, self.capture_mode)
        # the gate spends what the run asks its labellers (less the examples fit as labels, fit_examples)
        self.gate = UncertaintyGate(self.config.with_overrides(label_budget=self.asked_budget), self.rng)
        if self.config.fit_examples:
            self._fit_examples_as_labels()
        self.background_fit = (
            self.config.background_fit
            if self.config.background_fit is not None
            else not self.off_policy and (os.cpu_count() or 1) >= 2
        )
        if self.background_fit:
            try:
                self._worker = FitWorker.shared()  # started now: its imports overlap the first rollouts
            except OSError as e:
                warnings.warn(f"no fit process ({e}); the reward model is fit inline", stacklevel=2)
                self.background_fit = False
        assert self.queue is not None
        self.env_id = _env_id(self.training_env)
        if self._run_id is None:  # a later learn() with this callback goes on in the run it opened
            self._run_id = self._open_run()
            self._asked = self.queue.digests(self._run_id)  # a resumed run's windows count as asked
        self.queue.finish_run(self._run_id, finished=False)  # training (again): its windows are offered
        self.gate.asked = self.queue.asked(self.run_id)  # a resumed run keeps its spent budget
        if self.config.reset_agent:  # a resumed run that already reset its agent does not reset it again
            done = self.queue.latest_figures(self.run_id).get("agent_resets", 0.0) if self.resume else 0.0
            self.figures["agent_resets"] = max(self.figures["agent_resets"], done)

    def _check_model_spaces(self, model: RewardModel) -> None:
        """A reward model given to the callback must take the agent's observations and actions."""
        mine = (space_to_dict(model.observation_space), space_to_dict(model.action_space))
        agent = (space_to_dict(self.model.observation_space), space_to_dict(self.model.action_space))
        if mine != agent:
            raise ValueError(
                f"the reward model was made for observation space {model.observation_space} and action space "
                f"{model.action_space}, but the agent has {self.model.observation_space} and "
                f"{self.model.action_space}: pass a model fit on this env, or none to learn one"
            )

    def _init_replay_shaping(self) -> None:
        """Off-policy: the env's own reward per replay slot, and shaping for what the buffer already holds."""
        rb = self.model.replay_buffer  # type: ignore[attr-defined]
        run_dir = self.checkpoint_path.parent if self.resume and self.checkpoint_path else None
        # Kept across learn() calls; transitions stored before the callback count as env reward.
        saved = load_env_rewards(run_dir) if run_dir else None
        attached = False  # first attach (or a resume): the stored rewards are not this model's yet
        if saved is not None and saved.shape == rb.rewards.shape and not self._env_rewards.size:
            self._env_rewards, attached = saved.astype(np.float32), True
        elif self._env_rewards.shape != rb.rewards.shape:
            self._env_rewards, attached = rb.rewards.copy(), True
        if rb.optimize_memory_usage and self._terminal_next is None:
            self._terminal_next = (load_terminal_next(run_dir) if run_dir else None) or {}
        # A flush shapes what was stored since the last one, so it comes before the buffer wraps round: it
        # runs before its own step is stored, so up to one more than the steps counted await the next one.
        self._flush_every = max(1, min(RELABEL_EVERY, rb.buffer_size - 1))
        self._unshaped_from, self._steps_since_flush = rb.pos, 0
        assert self.reward_model is not None
        # Stored before this callback was attached; a later learn() finds its buffer shaped already.
        if attached and self.reward_model.trained and (rb.full or rb.pos):
            self._shape_replay()

    def _shape_replay(self, positions: np.ndarray | None = None) -> float:
        """Off-policy: gives the stored transitions at ``positions`` (None: all) the current learned reward."""
        assert self.reward_model is not None
        return shape_replay_buffer(
            self.model,  # type: ignore[arg-type]
            self._env_rewards,
            self.reward_model,
            self.config,
            positions,
            terminal_next=self._terminal_next,
        )

    @property
    def asked_budget(self) -> int | None:
        """The windows the run asks its labellers to score: ``label_budget``, less the examples it fits as
        labels (``fit_examples``). None: no budget."""
        budget = self.config.label_budget
        return budget if budget is None or not self.config.fit_examples else budget - len(self.examples)

    def _check_fit_examples(self) -> None:
        """``fit_examples`` needs examples to fit, a model being trained, and room in the budget after them."""
        budget, n = self.config.label_budget, len(self.examples)
        if not n:
            raise ValueError(
                "fit_examples fits the run's example windows as labels, but it was given none: pass "
                "examples=[LabelExample(window, score, why), ...] or drop fit_examples=True"
            )
        if not self.train_reward_model:
            raise ValueError(
                "fit_examples adds labels to a reward model being trained; this one is frozen: drop "
                "fit_examples=True, or fit the examples into the model before you load it"
            )
        if budget is not None and n >= budget:
            raise ValueError(
                f"fit_examples counts the {n} examples against label_budget={budget}, which leaves no window "
                f"to ask: raise label_budget above {n}"
            )

    def _fit_examples_as_labels(self) -> None:
        """``fit_examples``: each example window joins the label set, on its training side, as labeller
        ``EXAMPLES_LABELLER``. Refuses one whose steps do not fit the agent's spaces or window length."""
        shape, n_steps = self.model.observation_space.shape, self.config.window_len
        for i, example in enumerate(self.examples):
            w = example.window
            if w.obs.shape[0] != n_steps or w.obs.shape[1:] != shape:
                raise ValueError(
                    f"example {i} has {w.obs.shape[0]} steps of observations shaped {w.obs.shape[1:]}, but the "
                    f"run's windows have {n_steps} steps (window_len) of {shape}: build the examples with the "
                    "run's env and window_len"
                )
            if not self.labels.add(w, example.score, EXAMPLES_LABELLER, train=True):
                raise ValueError(f"example {i} holds NaN or inf: it cannot be a label")
            self._label_window_ids.append(-1)  # no window of the queue

    def _open_run(self) -> int:
        """The run's id in the queue: created, or for ``resume`` found and checked against this callback."""
        assert self.queue is not None
        config = {
            "window_len": self.config.window_len,
            "observation_space": space_to_dict(self.model.observation_space),
            "action_space": space_to_dict(self.model.action_space),
        }
        # What the page replays and shows a window with; not checked on resume.
        shown = {
            "env_spec": env_spec(self.training_env),
            "task": self.task or self.config.task,
            "rubric": self.config.rubric,
            "examples": [e.to_json() for e in self.examples],
        }
        row = self.queue.run(self.run_name) if self.resume else None
        if row is None:
            try:
                return self.queue.create_run(
                    self.run_name,
                    env_id=self.env_id,
                    label_budget=self.asked_budget,
                    config={**config, **shown},
                )
            except RunExistsError:
                if not self.resume:
                    self._refuse_a_used_run()
                row = self.queue.run(self.run_name)  # another trainer of this run created it just now
                assert row is not None
        stored = {"env_id": row.env_id, "label_budget": row.label_budget, **json.loads(row.config_json)}
        names = {"observation_space": "observation space", "action_space": "action space"}
        for key, mine in {**config, "env_id": self.env_id, "label_budget": self.asked_budget}.items():
            if key in stored and stored[key] != mine and not (key == "env_id" and not (mine and stored[key])):
                raise ValueError(
                    f"run {self.run_name!r} in {self.queue.where} was recorded with {names.get(key, key)} "
                    f"{stored[key]}, but this callback has {mine}: resume it with the same settings and env, "
                    "or start a fresh run under a new run_name"
                )
        assert row.id is not None
        return row.id

    def _on_training_start(self) -> None:
        self.total_timesteps = int(
            self.locals.get("total_timesteps", getattr(self.model, "_total_timesteps", 1))
        )
        self._shaped_at = -1
        self._started = (time.monotonic(), self.num_timesteps)  # for the time left the page shows
        if self._vec_normalize is not None and not self.off_policy:
            self._raw_obs = np.array(self._vec_normalize.get_original_obs())  # a copy
        if not self.off_policy:
            self._hook_returns()
        if self.train_reward_model:
            self.capture.start()

    def _hook_returns(self) -> None:
        """On-policy: shapes each rollout just before SB3 computes its returns and advantages, so they are
        computed once, from the shaped rewards.

        SB3 calls ``rollout_buffer.compute_returns_and_advantage`` after the rollout's last step and before
        ``on_rollout_end``; the buffer's rewards then already hold the time-out bootstraps, so the learned
        reward is added to those, as it would be at rollout end. The buffer's own method is restored when
        training ends. Where the hook does not run (another buffer), rollout end shapes and recomputes.
        """
        rb = self.model.rollout_buffer  # type: ignore[attr-defined]
        sb3_compute = type(rb).compute_returns_and_advantage  # never a hook a run that raised left behind

        def compute_returns_and_advantage(buffer: Any, last_values: Any, dones: np.ndarray) -> None:
            # A copy of the buffer (deepcopy rebinds the method to the copy) is not shaped.
            if buffer is self._hooked_buffer and self._shaped_at != self.num_timesteps:
                self._before_returns(recompute=False)
            sb3_compute(buffer, last_values=last_values, dones=dones)

        rb.compute_returns_and_advantage = types.MethodType(compute_returns_and_advantage, rb)
        self._hooked_buffer = rb

    def _unhook_returns(self) -> None:
        rb, self._hooked_buffer = self._hooked_buffer, None
        if rb is not None and "compute_returns_and_advantage" in vars(rb):
            del rb.compute_returns_and_advantage

    def _before_returns(self, recompute: bool) -> None:
        """On-policy, once a rollout is complete: joins a background fit (``fit_overlap`` rollouts after the
        one it started after), then shapes the rollout (once)."""
        if self._fit is not None and self._rollouts - self._fit_started >= self.config.fit_overlap:
            self._finish_fit()  # before shaping: the rollout is shaped by the same model as without a thread
        self._rollouts += 1
        self._shaped_at = self.num_timesteps
        self._shape_rollout(recompute)

    def _on_step(self) -> bool:
        assert self.reward_model is not None
        loc = self.locals
        actions = np.asarray(loc.get("clipped_actions", loc["actions"]))
        dones, infos, rewards = loc["dones"], loc["infos"], loc["rewards"]
        obs, next_obs = self._step_observations(dones, infos)
        ended: np.ndarray | None = None  # on-policy: the envs whose episode terminated at this step
        if self.off_policy:
            rb = self.model.replay_buffer  # type: ignore[attr-defined]
            # This step's env reward, where the buffer will store it (raw under VecNormalize, as SB3 stores).
            vn = self._vec_normalize
            self._env_rewards[rb.pos] = rewards if vn is None else vn.get_original_reward()
            if self._terminal_next is not None:
                self._terminal_next.pop(rb.pos, None)  # the slot is about to be overwritten
                if np.any(dones):
                    assert next_obs is not None
                    self._terminal_next[rb.pos] = (np.array(dones, dtype=bool), next_obs.copy())
            self._steps_since_flush += 1
            if self._steps_since_flush >= self._flush_every:
                self._shape_new_transitions()
        else:
            # Kept until rollout end, where the whole rollout is shaped in one batch (see _shape_rollout).
            assert next_obs is not None
            ended = terminated_flags(dones, infos)
            code = ended.astype(np.int8)  # 1: terminated, 2: terminated in success (success_top)
            if self.config.success_top:
                for i in ended.nonzero()[0].tolist():
                    if infos[i].get("is_success"):
                        code[i] = 2
            self._rollout.record(self.model.rollout_buffer.pos, obs, actions, next_obs, code)  # type: ignore[attr-defined]
        if self.train_reward_model:
            assert next_obs is not None
            self._collect(obs, actions, next_obs, dones, infos, ended)
        return True

    def _step_observations(
        self, dones: np.ndarray, infos: list[dict[str, Any]]
    ) -> tuple[np.ndarray, np.ndarray | None]:
        """The step's pre-step and real next observations, raw under VecNormalize (next: None where unused).

        SB3 stores raw observations in a replay buffer under VecNormalize (``_last_original_obs``, and the
        terminal observation unnormalised), so the reward model is fit and evaluated on raw ones everywhere.
        """
        vn, loc = self._vec_normalize, self.locals
        needed = self.train_reward_model or not self.off_policy or self._terminal_next is not None
        if vn is None:
            obs: np.ndarray = self.model._last_obs  # type: ignore[assignment]  # pre-step: SB3 replaces it after this hook
            return obs, real_next_obs(loc["new_obs"], dones, infos) if needed else None
        if self.off_policy:
            obs = self.model._last_original_obs  # type: ignore[assignment]
        else:
            assert self._raw_obs is not None
            obs = self._raw_obs
        new_raw = np.array(vn.get_original_obs())  # a copy: VecNormalize reuses its array
        if not self.off_policy:
            self._raw_obs = new_raw  # the next step's pre-step obs (the reset one where done)
        if not needed:
            return obs, None
        nxt = new_raw.copy()
        for i in np.asarray(dones).reshape(-1).nonzero()[0].tolist():
            if "terminal_observation" in infos[i]:  # VecNormalize normalised it in place
                real = vn.unnormalize_obs(infos[i]["terminal_observation"])
                nxt[i] = (
                    np.rint(np.asarray(real)) if np.issubdtype(nxt.dtype, np.integer) else real
                )  # uint8 images
        return obs, nxt

    def _on_rollout_start(self) -> None:
        if self._reset_pending:  # reset_agent, on-policy: a new policy and optimiser collect this rollout
            buffer = self.model.rollout_buffer  # type: ignore[attr-defined]
            self.model._setup_model()
            self.model.rollout_buffer = buffer  # type: ignore[attr-defined]  # the one collect_rollouts fills
            self._reset_pending = False

    def _on_rollout_end(self) -> None:
        if not self.off_policy and self._shaped_at != self.num_timesteps:  # SB3 did not call the hook
            self._before_returns(recompute=True)
        if self._fit is not None and self.off_policy:  # the fit started at the last sync (on-policy agents
            self._finish_fit()  # join theirs before shaping a rollout)
        if self.train_reward_model and self.num_timesteps - self._last_sync >= self.sync_every:
            self.sync()

    def _on_training_end(self) -> None:
        if not self.off_policy:
            self._unhook_returns()
        if self._fit is not None:
            self._finish_fit()
        if self.off_policy:
            self._shape_new_transitions()
        if self.train_reward_model:
            self.sync()
            assert self.queue is not None
            self.queue.finish_run(self.run_id)  # the page offers its windows no more, and says so
            self._read_new_labels()  # labels given while the last sync fitted: the run was still live
            if self._fit is not None:
                self._finish_fit()  # the run's last model is complete, saved and used to re-shape the replay buffer
                self.figures.update(self._fit_figures)
                self._fit_figures = {}
            if len(self.labels) > self._labels_at_fit:  # every label given while the run was live is fit
                self.figures.update(self.update_reward_model())
            self.queue.record_figures(
                self.run_id, self.num_timesteps, {"labels_used": float(len(self.labels)), "finished": 1.0}
            )
        self._worker = None  # the process's worker stays up for later runs

    # --- shaping the learner's reward ----------------------------------------------------------------------
    def _shaped(
        self,
        obs: np.ndarray,
        actions: np.ndarray,
        next_obs: np.ndarray,
        terminated: np.ndarray | None = None,
        succeeded: np.ndarray | None = None,
    ) -> np.ndarray:
        """``reward_scale * r_hat`` for a batch of transitions, non-finite values zeroed (and counted);
        ``terminated`` (N bool) is used by ``potential_discount`` only, ``succeeded`` (N bool) by
        ``success_top`` only."""
        assert self.reward_model is not None
        options: dict[str, Any] = {}  # agent_reward's, for the options that measure Phi from its top
        if self.config.potential_discount:
            gamma = float(self.model.gamma)  # type: ignore[attr-defined]  # on-policy: checked at the start
            options.update(discount=gamma, terminated=terminated, top=self._phi_top)
        if self.config.success_top and succeeded is not None and succeeded.any():
            options.update(succeeded=succeeded, success_phi=self._phi_top)
        scale = self.config.reward_scale * self.fade()
        r_hat = scale * self.reward_model.agent_reward(
            obs,
            actions,
            next_obs,
            normalize=self.config.normalize_reward,
            optimism=self.config.optimism,
            **options,
        )
        bad = ~np.isfinite(r_hat)
        if bad.any():
            self.figures["nonfinite_dropped"] += int(bad.sum())
            r_hat[bad] = 0.0
        return r_hat

    def _progress(self) -> float:
        """The share of the run's transitions done so far."""
        return self.num_timesteps / max(1, self.total_timesteps)

    def fade(self) -> float:
        """The share of ``reward_scale`` the learned reward is paid at now: 1, falling linearly to 0 over the
        last ``reward_fade`` of the run. A rollout is shaped at its end, so it is paid the share of that moment
        (the run's last rollout is paid 0)."""
        fade = self.config.reward_fade
        if not fade:
            return 1.0
        left = 1.0 - self._progress()
        return float(min(1.0, max(0.0, left / fade)))

    def _shape_rollout(self, recompute: bool) -> None:
        """Adds the learned reward to the whole rollout buffer in one batch (``recompute``: then recomputes
        returns and advantages, with the last values and dones SB3 used).

        SB3 has already added the time-out bootstrap ``gamma * V(terminal_obs)`` to ``rewards``; this adds to
        it, never overwrites it.
        """
        assert self.reward_model is not None
        bonus = self._novelty if self.config.explore > 0 else None
        if not self.reward_model.trained and bonus is None:
            return
        rb = self.model.rollout_buffer  # type: ignore[attr-defined]
        n = rb.buffer_size if rb.full else rb.pos
        obs, actions, next_obs, code = self._rollout.get(n)
        r_hat = (  # env-major, see RolloutRecord.get
            self._shaped(obs, actions, next_obs, code > 0, code == 2)
            if self.reward_model.trained
            else np.zeros(len(obs), dtype=np.float32)
        )
        if bonus is not None:
            extra = bonus(next_obs, self._progress())
            self.logger.record("feedback/explore_bonus", 0.0 if extra is None else float(extra.mean()))
            if extra is not None:
                r_hat += self.config.reward_scale * extra
        rb.rewards[:n] += r_hat.reshape(-1, n).T.astype(rb.rewards.dtype)
        if self.config.reward_fade:
            self.logger.record("feedback/reward_fade", self.fade())
        if recompute:
            rb.compute_returns_and_advantage(last_values=self.locals["values"], dones=self.locals["dones"])

    def _shape_new_transitions(self) -> None:
        """Off-policy: gives the transitions stored since the last call the current learned reward."""
        assert self.reward_model is not None
        rb = self.model.replay_buffer  # type: ignore[attr-defined]
        start, end = self._unshaped_from, rb.pos
        self._unshaped_from, self._steps_since_flush = end, 0
        if self.reward_model.trained and start != end:
            positions = np.arange(start, end if end > start else end + rb.buffer_size) % rb.buffer_size
            self._shape_replay(positions)

    # --- the work, handed to the parts ---------------------------------------------------------------------
    def _collect(
        self,
        obs: np.ndarray,
        actions: np.ndarray,
        next_obs: np.ndarray,
        dones: np.ndarray,
        infos: list[dict[str, Any]],
        terminated: np.ndarray | None = None,
    ) -> None:
        """Keeps the step for the window buffer, which cuts its windows in one batch at the next sync
        (``terminated``: the step's ``terminated_flags``, where the caller has them)."""
        key = self.config.truth_key
        if not self._truth_checked:
            self._truth_checked = True
            if self.scorer is not None and key not in infos[0]:
                raise KeyError(
                    f"the env's info has no {key!r} key, which the simulated scorer needs: put the per-step truth "
                    f"there or pass truth_key=<your key> (info keys seen: {sorted(infos[0])})"
                )
        states = self.capture.step(infos)
        self.buffer.record(
            obs, actions, next_obs, dones, infos, truth_key=key, render_states=states, terminated=terminated
        )

    def _take_windows(self) -> None:
        """Moves the windows completed since the last sync to the candidates; NaN/inf ones are dropped."""
        windows, finite = self.buffer.cut()
        for w, ok in zip(windows, finite, strict=True):
            if ok:
                self._candidates.append(w)
            elif self.config.nonfinite == "raise":
                raise ValueError(f"NaN or inf in a window from sub-env {w.env_index} at step {w.start_step}")
            else:
                self.figures["nonfinite_dropped"] += 1
        self.figures["windows_seen"] += len(windows)

    def sync(self) -> dict[str, float]:
        """One round trip with the people (or the scorer): ask about new windows, take the labels that came
        back, refit when enough did, and log the run's figures. Returns this sync's figures."""
        assert self.queue is not None
        self._last_sync = self.num_timesteps
        figures = self._ask_for_labels()
        if self.scorer is not None:
            self._score_pending()
        figures.update(self._wait_for_labels())
        self._read_new_labels()
        figures.update(self._fit_if_due())
        if self.config.reset_agent and not self.figures["agent_resets"] and self._labels_complete():
            figures.update(self._reset_agent())
        figures.update(self._run_figures())
        self.figures.update(figures)
        for k, v in figures.items():
            self.logger.record(f"feedback/{k}", v)
        # Each labeller's agreement: not in the stdout table, as their fit figures are not.
        for k, v in self._labeller_agreement.items():
            self.logger.record(f"feedback/{k}", v, exclude=("stdout", "log"))
        self.queue.record_figures(self.run_id, self.num_timesteps, figures)
        return figures

    def _ask_for_labels(self) -> dict[str, float]:
        """Cuts the windows completed since the last sync and queues the ones the gate picks."""
        self._take_windows()
        return self._gate_candidates() if self._candidates else {}

    def _wait_for_labels(self) -> dict[str, float]:
        """``wait_for_labels``: while someone is labelling (a window on their screen, or a label in the last
        ``labeller_idle`` seconds), holds training while more than ``label_lag`` asked windows are
        unanswered, up to ``max_label_wait`` seconds, so the agent never outruns the people scoring. With
        nobody at the page, training goes on. The page sees the wait (figure ``waiting_for_labels``) and
        the trainer's heartbeat while it lasts."""
        assert self.queue is not None
        pace = self.config.wait_for_labels
        if not (self.scorer is None if pace is None else pace):
            return {}
        t0 = time.monotonic()
        deadline, beat = t0 + self.config.max_label_wait, 0.0
        while True:
            counts = self.queue.counts(self.run_id)
            waiting = counts["pending"] + counts["leased"]
            now = time.monotonic()
            if waiting <= self.config.label_lag or now >= deadline:
                break
            if not self.queue.someone_labelling(self.run_id, self.config.labeller_idle):
                break
            if now - beat >= 2.0:  # the page tells a live trainer that waits from a dead one
                self.queue.record_figures(
                    self.run_id,
                    self.num_timesteps,
                    {"waiting_for_labels": float(waiting), "heartbeat": time.time()},
                )
                beat = now
            time.sleep(0.25)
        waited = time.monotonic() - t0
        self.figures["label_wait_seconds"] = self.figures.get("label_wait_seconds", 0.0) + waited
        return {"waiting_for_labels": 0.0, "label_wait_seconds": self.figures["label_wait_seconds"]}

    def _read_new_labels(self) -> None:
        """Adds the labels that arrived since the last sync to the training set."""
        assert self.queue is not None
        if self.queue.latest_label_id(self.run_id) > self._last_label_id:  # often none, with people
            for scored in self.queue.labels_since(self._last_label_id, self.run_id):
                self._last_label_id = scored.label_id
                # A repeat's label is a second measurement of its window: a sample of its own in the fit, on
                # the side of the held-out split its window was first put on (LabelSet.add).
                if self.labels.add(scored.window, scored.score, scored.labeller):
                    self._label_window_ids.append(scored.window_id)
                    self.repeats.add_labelled(scored.window)
                self._scored.append((scored.window.digest(), scored.labeller, scored.score))
            if self._scored:
                keys, who, scores = zip(*self._scored, strict=True)
                pairs = ScorePairs.of(keys, who, scores)
                self._agreement, self._labeller_agreement = pairs.logger_figures(), pairs.labeller_figures()

    def _fit_if_due(self) -> dict[str, float]:
        """The figures of a background fit joined since the last sync, and of a fit started now if one is due
        (inline: its figures; in the fit process: none until it is joined)."""
        figures, self._fit_figures = self._fit_figures, {}
        if self._fit is None and self._refit_due():  # fit_overlap: one fit at a time
            if self.background_fit or self.config.fit_overlap:
                figures.update(self._start_fit())
            else:
                figures.update(self.update_reward_model())
        return figures

    def _run_figures(self) -> dict[str, float]:
        """The run's counters, the label set's size, and the agent's own figures on the env's reward
        (``Monitor`` sits inside the shaping), for the logger and the page."""
        figures = {k: float(self.figures[k]) for k in COUNTERS}
        figures.update(self._time_left())
        figures["labels_used"] = float(len(self.labels))
        figures["labels_dropped"] = float(self.labels.dropped)
        if self.config.fit_examples:
            figures["example_labels"] = float(len(self.examples))  # of labels_used
        if self.config.repeat_fraction:
            figures["repeats_queued"] = float(self.figures.get("repeats_queued", 0.0))
        figures.update(self._agreement)
        if self.model.ep_info_buffer:
            figures["ep_rew_mean"] = float(np.mean([ep["r"] for ep in self.model.ep_info_buffer]))
        if self.model.ep_success_buffer:
            figures["success"] = float(np.mean(self.model.ep_success_buffer))
        return figures

    def _time_left(self) -> dict[str, float]:
        """How far through its ``learn()`` the run is, and the seconds left at this call's pace so far."""
        total = getattr(self, "total_timesteps", 0)
        if not total or not hasattr(self, "_started"):
            return {}
        t0, steps0 = self._started
        done, elapsed = self.num_timesteps - steps0, time.monotonic() - t0
        figures = {"progress": min(1.0, self.num_timesteps / total)}
        if done > 0 and elapsed > 0:
            figures["seconds_left"] = max(0.0, (total - self.num_timesteps) * elapsed / done)
        return figures

    def _score_pending(self) -> None:
        """An in-process scorer scores the run's pending windows: its own ``label_pending`` where it has one,
        else ``score(window)`` for each. A window another labeller scored first keeps their score."""
        assert self.queue is not None and self.scorer is not None
        try:
            label_pending = getattr(self.scorer, "label_pending", None)
            if label_pending is not None:
                label_pending(self.queue, self.run_id)
            else:
                score_pending(self.scorer, self.queue, self.run_id)
        except AlreadyLabelledError as e:  # raced another process; the rest are scored at the next sync
            if self.verbose:
                print(f"feedback: {e}; another labeller scored it first")

    def _refit_due(self) -> bool:
        """Whether enough labels arrived since the last fit (fits cost more as the label set grows), or the
        budget's last labels did: once every asked window is answered no more will come, and labels short of
        ``retrain_every`` would otherwise reach only the model saved at the run's end, never the agent."""
        assert self.reward_model is not None
        new = len(self.labels) - self._labels_at_fit
        if len(self.labels) and not self.reward_model.trained:
            return True
        if new >= max(self.config.retrain_every, self.config.retrain_growth * self._labels_at_fit):
            return True
        return new > 0 and self.asked_budget is not None and self._labels_complete()

    def _labels_complete(self) -> bool:
        """Whether the whole label budget was asked and every asked window is labelled (or set aside)."""
        assert self.queue is not None and self.asked_budget is not None
        if self.gate.asked < self.asked_budget:
            return False
        counts = self.queue.counts(self.run_id)
        return counts.get("pending", 0) + counts.get("leased", 0) == 0

    def _reset_agent(self) -> dict[str, float]:
        """``reset_agent``: fits the last labels if a fit has not seen them, then re-creates the agent's networks.

        SB3's ``_setup_model`` builds a new policy (actor, critics, targets), optimisers and, for SAC, the
        entropy coefficient; it keeps an existing replay buffer, whose rewards are the final model's. A fit
        still running in the fit process defers the reset to the sync after it is joined.
        """
        figures: dict[str, float] = {}
        if self._fit is None and self._labels_at_fit < len(self.labels):
            figures.update(self.update_reward_model())  # the labels that arrived after the last fit
        if self._fit is not None:
            return figures
        if self.off_policy:
            self.model._setup_model()
        else:
            self._reset_pending = (
                True  # at the next rollout's start: this rollout is the old policy's to train on
            )
        self.figures["agent_resets"] += 1
        figures["agent_reset_step"] = float(self.num_timesteps)
        if self.verbose:
            print(f"feedback: budget spent and fitted; agent re-initialised at step {self.num_timesteps}")
        return figures

    def _gate_candidates(self) -> dict[str, float]:
        assert self.queue is not None and self.reward_model is not None
        cands, self._candidates = self._candidates, []
        self._keep_for_truth(cands)
        cands = self._not_asked_yet(cands)
        if not cands:
            return {}
        batch = stack_windows(cands)
        ret, var = self.reward_model.predict_windows(batch)
        ends_used = self.config.terminal_fraction or self.config.terminal_first
        ends = np.array([w.terminated for w in cands]) if ends_used else None
        decision = self.gate.select(var, self.num_timesteps, self.total_timesteps, returns=ret, terminal=ends)
        picked, priorities = [cands[i] for i in decision.picked], var[decision.picked].tolist()
        # Windows taken for ending their episode go to the front of the page's queue, whatever their variance.
        priorities[: decision.forced] = [float(var.max())] * decision.forced
        picked, repeats, priorities = self._with_repeats(picked, priorities, decision.forced)
        self._asked.update(w.digest() for w in picked)
        # Within the run's budget, which the queue enforces for every trainer of the run.
        if picked or repeats:
            ids = self.queue.enqueue(
                self.run_id,
                picked + repeats,
                priorities,
                env_id=self.env_id,
                render_kind=self.capture.kind,
            )
            self.figures["windows_queued"] += len(ids)
            if repeats:
                self.figures["repeats_queued"] = self.figures.get("repeats_queued", 0.0) + max(
                    0, len(ids) - len(picked)
                )
            self.gate.asked = self.queue.asked(self.run_id)
        out = {"gate_threshold": decision.threshold, "candidate_var_mean": float(var.mean())}
        # Diagnostic, once per model: how the freshly fit model's per-step reward tracks the truth on new windows.
        if self._corr_due and self.reward_model.trained and all(w.truth is not None for w in cands):
            self._corr_due = False
            m = batch["mask"]
            pred, _ = self.reward_model.predict_steps(
                batch["obs"][m], batch["actions"][m], batch["next_obs"][m]
            )
            truth = np.stack([w.truth for w in cands])[m]  # type: ignore[misc]
            if pred.std() > 0 and truth.std() > 0:
                out["rp_truth_corr"] = float(np.corrcoef(pred, truth)[0, 1])
        return out

    def _with_repeats(
        self, picked: list[Window], priorities: list[float], forced: int = 0
    ) -> tuple[list[Window], list[Window], list[float]]:
        """``repeat_fraction``: gives up the gate's least uncertain picks to labelled windows shown again
        (``rp_callback.repeats``), which bypass the dedupe on purpose. Returns the new picks, the repeats and
        every priority in that order: a repeat takes the priority of the pick it replaced, so the page serves
        it among this batch's windows (its own variance, low once labelled, would put it behind every new one).
        The first ``forced`` picks (``GateDecision.forced``) are never given up.
        """
        assert self.queue is not None
        n = min(self.repeats.how_many(len(picked)), len(picked) - forced)
        repeats = self.repeats.draw(n, open_digests(self.queue, self.run_id)) if n else []
        if not repeats:
            return picked, [], priorities
        rank = np.asarray(priorities, dtype=float)
        rank[:forced] = np.inf  # kept whatever their priority
        order = np.argsort(-rank, kind="stable")
        keep, give_up = order[: len(picked) - len(repeats)], order[len(picked) - len(repeats) :]
        return [picked[i] for i in keep], repeats, [priorities[i] for i in (*keep, *give_up)]

    def _not_asked_yet(self, cands: list[Window]) -> list[Window]:
        """The candidates unlike any window this run has queued (and unlike each other): a person is never
        asked the same thing twice, and a window already labelled is in the training set as it is."""
        out, seen = [], set()
        for w in cands:
            d = w.digest()
            if d not in self._asked and d not in seen:
                seen.add(d)
                out.append(w)
        self.figures["duplicates_dropped"] += len(cands) - len(out)
        return out

    def _keep_for_truth(self, cands: list[Window]) -> None:
        """Reservoir-samples the windows that carry a truth, so ``rp_truth_corr_all`` is measured on a broad
        sample of the whole run rather than on the newest windows only."""
        for w in cands:
            if w.truth is None:
                continue
            self._truth_seen += 1
            if len(self._reservoir) < TRUTH_RESERVOIR:
                self._reservoir.append(w)
            else:
                j = int(self._reservoir_rng.integers(self._truth_seen))
                if j < TRUTH_RESERVOIR:
                    self._reservoir[j] = w

    def update_reward_model(self) -> dict[str, float]:
        """Refits the ensemble on every label so far, saves it, re-shapes the replay buffer, re-prioritises."""
        assert self.reward_model is not None and self.queue is not None
        batch, targets = self.labels.batch()
        figures = fit_reward_model(
            self.reward_model, batch, targets, self.rng, self.labels.held_out(), self.labels.labellers()
        )
        self._labels_at_fit = len(self.labels)
        return self._after_fit(figures, batch)

    def _publish_labeller_figures(self, predicted: np.ndarray) -> None:
        """How far each labeller's scores sit from the model just fit (``rp_callback.labellers``): logged as
        ``feedback/labeller/<name>/...`` (not in the stdout table, which one row per labeller and figure
        would crowd) and stored with each fitted window's (given, predicted, labeller) for the page, and for a
        grid env the learned potential over the map (``rp_callback.potential_map``)."""
        assert self.reward_model is not None and self.queue is not None
        n = len(predicted)  # the first n labels: a background fit's batch is the label set as it was then
        model = self.reward_model
        figures = fit_figures(
            predicted,
            np.asarray(self.labels.targets[:n]),
            self.labels.labellers()[:n],
            self._label_window_ids[:n],
            model.calibration if model.config.calibration == "affine" else None,
        )
        for key, value in logger_figures(figures).items():
            self.logger.record(f"feedback/{key}", value, exclude=("stdout", "log"))
        figures["potential"] = potential_grid(model, self.labels.windows[:n])  # grid envs: Phi over the map
        record_fit_figures(
            self.queue, self.run_id, self.num_timesteps, {"fit": int(self.figures["fits"]), **figures}
        )

    def _start_fit(self) -> dict[str, float]:
        """``background_fit``: the worker process fits a copy of the model on every label so far.

        Returns the figures of an inline fit when the worker is not ready yet, else nothing (yet). With
        ``fit_overlap``, a fit the worker cannot take is done here on a copy and held until its join, so the
        model changes at the same rollout either way.
        """
        assert self.reward_model is not None
        batch, targets = self.labels.batch()
        if self._worker is None and self.background_fit:  # sync() outside learn(): _init_callback did not
            self._worker = FitWorker.shared()
        # Without fit_overlap the generator goes with the fit and its state comes back at the join; nothing
        # draws from it in between (the next gate runs after the join), so the run is the inline run, bit for
        # bit. With it, the gates in between draw from the run's generator, so the fit gets one of its own.
        overlap = self.config.fit_overlap > 0
        rng = np.random.default_rng(self.rng.integers(2**63)) if overlap else self.rng
        held_out, labellers = self.labels.held_out(), self.labels.labellers()
        job = (self.reward_model, batch, targets, rng, held_out, labellers)
        if self._worker is None or not self._worker.submit(*job):  # inline, or the child is still starting
            if not overlap:
                return self.update_reward_model()
            self._held_fit = fit_job((copy.deepcopy(self.reward_model), *job[1:]))
        self._labels_at_fit = len(self.labels)
        self._fit, self._fit_started = batch, self._rollouts
        return {}

    def _finish_fit(self) -> None:
        """Waits for the worker's fit (usually long done), swaps the new model in and does what follows a fit."""
        assert self._fit is not None
        batch, self._fit = self._fit, None
        if self._held_fit is not None:
            (model, figures, _), self._held_fit = self._held_fit, None
        else:
            assert self._worker is not None
            model, figures, rng = self._worker.result()
            if not self.config.fit_overlap:  # the fit drew from the run's generator: its state comes back
                self.rng.bit_generator.state = rng.bit_generator.state  # in place: the gate holds it
        self.reward_model = model
        self._fit_figures = self._after_fit(figures, batch)

    def _after_fit(self, figures: dict[str, float], batch: dict[str, np.ndarray]) -> dict[str, float]:
        assert self.reward_model is not None and self.queue is not None
        self.figures["fits"] += 1
        self._corr_due = True
        pred, var = self.reward_model.predict_windows(batch)
        out = {f"rp_{k}": v for k, v in figures.items()}
        out["labelled_var_mean"] = float(var.mean())
        self._publish_labeller_figures(pred)
        if len(self._reservoir) >= 10:  # predicted against true window return, over the whole run so far
            pred, _ = self.reward_model.predict_windows(stack_windows(self._reservoir))
            truth = np.array([w.true_return for w in self._reservoir])
            if pred.std() > 0 and truth.std() > 0:
                out["rp_truth_corr_all"] = float(np.corrcoef(pred, truth)[0, 1])
        out["reward_sigma"] = float(self.reward_model.r_std)
        if self.config.potential_discount or self.config.success_top:  # Phi's top on the labelled states
            mask = batch["mask"].astype(bool)
            states = np.concatenate([batch["obs"][mask], batch["next_obs"][mask]])
            self._phi_top = float(self.reward_model.potential(states, self.config.optimism).max())
            out["potential_top"] = self._phi_top
        if self.checkpoint_path is not None:
            self.reward_model.save(self.checkpoint_path)
        if self.off_policy:
            self._unshaped_from, self._steps_since_flush = self.model.replay_buffer.pos, 0  # type: ignore[attr-defined]
            out["replay_shaping_ms"] = self._shape_replay()
        # A repeat keeps the priority it was queued with (see _with_repeats).
        pending = [
            (i, w) for i, w in self.queue.pending(self.run_id) if w.digest() not in self.repeats.labelled
        ]
        if pending:
            _, pvar = self.reward_model.predict_windows(stack_windows([w for _, w in pending]))
            self.queue.update_priorities([i for i, _ in pending], pvar.tolist())
        return out
