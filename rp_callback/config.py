"""The library's knobs: one frozen dataclass, a line each."""

from __future__ import annotations

import numbers
from dataclasses import dataclass, field, replace
from typing import Any, Literal

StepForm = Literal["potential", "free", "sas"]
GateMode = Literal["budget", "threshold"]
LossName = Literal["mse", "student_t"]
Calibration = Literal["none", "affine"]
Trunk = Literal["auto", "mlp", "cnn"]

SCORE_LOW = 1.0
SCORE_HIGH = 10.0
MIN_SLOPE = 0.05  # a labeller's calibration map stays increasing: a higher return never means a lower score


def score_to_target(score: float) -> float:
    """The fixed affine map from a 1..10 score to the regression target for a window's return, in [-1, 1]."""
    return (score - 5.5) / 4.5


@dataclass(frozen=True)
class RewardNetConfig:
    """Shape and fitting of the reward-predictor ensemble."""

    form: StepForm = (
        "potential"  # per-step reward: "potential" Phi(s')-Phi(s), "free" r(s,a), "sas" r(s,a,s')
    )
    ensemble_size: int = 5  # members, each fit on its own bootstrap resample
    trunk: Trunk = "auto"  # what reads the observation: "auto" a CNN for images (H, W, C or C, H, W), else
    # the MLP; "mlp" the MLP also over flattened pixels; "cnn" refuses anything but images
    hidden: tuple[int, ...] = (64, 64)  # widths of each member's hidden layers (ReLU)
    prior_scale: float | None = None  # std of each member's random prior function f; None: 0.2 for the
    # potential form (a window return is f(end) - f(start)), 0.2 / window_len for "free"/"sas" (a sum of W f's)
    prior_gain: float = 5.0  # the prior's length scale is ~1/gain in scaled input units
    prior_features: int = 64  # random Fourier features of the prior
    lr: float = 3e-3  # Adam learning rate
    weight_decay: float = 1e-4  # Adam L2 penalty
    batch_size: int = 128  # windows per minibatch
    max_epochs: int = 200  # upper bound on passes over the training split per fit
    patience: int = 10  # epochs without validation improvement before the fit stops early
    min_rel_improvement: float = (
        0.0  # an epoch improves only if it lowers the best validation loss by this share
    )
    min_updates_per_epoch: int = 10  # minibatch updates per epoch, however few the windows
    fit_threads: int = 1  # torch threads of each fit, in the fit worker and inline alike (the caller's count
    # is restored after it): the same bits wherever a fit runs, and a fit worker that takes one core beside
    # the agent's threads, not as many as the agent has (docs/performance.md: "torch's own thread count");
    # 0: the caller's count
    val_fraction: float = 0.2  # held-out share of the labelled windows (none below 10 windows)
    bootstrap: bool = True  # resample each member's training split with replacement
    reinit: bool = False  # re-initialise the members before every fit instead of warm-starting
    loss: LossName = (
        "mse"  # per-window regression loss: "mse", or "student_t" (a few random scores can't drag it)
    )
    student_t_nu: float = 3.0  # "student_t": degrees of freedom (small: heavier tails, more robust)
    student_t_scale: float = 0.2  # "student_t": the error scale in label units (1 score point = 0.22)
    rank_weight: float = 0.0  # share of a pairwise ranking loss over each labeller's own windows (scale-free)
    rank_temperature: float = 0.1  # ranking loss: the return difference (label units) of a confident pair
    calibration: Calibration = "none"  # "affine": fit each labeller's own use of the scale with the model
    calibration_prior: float = 10.0  # pseudo-labels pulling each labeller's map (and noise) to the pooled one
    weigh_labellers: bool = False  # weigh each labeller's windows by how well the last fit explains their
    # scores (1 / their residual variance, pulled toward the pooled one): a careless labeller counts for less
    optimism_floor: float = 0.0  # potential form: the optimism bonus pays only the ensemble spread above this
    # quantile of its spread on labelled states (0: all of it), so members fitting noisy labels differently
    # where labels already exist make no bumps the agent is drawn to
    still_cost: bool = False  # potential form: learn a cost c >= 0 per step that changes nothing (a bump into
    # a wall, standing still; next_obs == obs), paid to the agent as -c: people score a window where the agent
    # stays put as bad, which the potential alone cannot say (it makes such a step exactly neutral)

    def __post_init__(self) -> None:
        if self.loss not in ("mse", "student_t"):
            raise ValueError(f"loss must be 'mse' or 'student_t', got {self.loss!r}")
        if not 0.0 <= self.rank_weight <= 1.0:
            raise ValueError(f"rank_weight must be in [0, 1], got {self.rank_weight}")
        if self.calibration not in ("none", "affine"):
            raise ValueError(f"calibration must be 'none' or 'affine', got {self.calibration!r}")
        if self.student_t_nu <= 0 or self.student_t_scale <= 0 or self.rank_temperature <= 0:
            raise ValueError("student_t_nu, student_t_scale and rank_temperature must be > 0")
        if self.calibration_prior < 0:
            raise ValueError(f"calibration_prior must be >= 0, got {self.calibration_prior}")
        if self.form not in ("potential", "free", "sas"):
            raise ValueError(f"form must be 'potential', 'free' or 'sas', got {self.form!r}")
        if not 0.0 <= self.optimism_floor <= 1.0:
            raise ValueError(f"optimism_floor is a quantile in [0, 1], got {self.optimism_floor}")
        if self.still_cost and self.form != "potential":
            raise ValueError(
                f"still_cost is for form='potential'; the {self.form!r} form's per-step net can already learn "
                "what a step that changes nothing is worth"
            )
        if self.trunk not in ("auto", "mlp", "cnn"):
            raise ValueError(f"trunk must be 'auto', 'mlp' or 'cnn', got {self.trunk!r}")
        if self.fit_threads < 0:
            raise ValueError(
                f"fit_threads must be >= 0 (0: the caller's torch thread count), got {self.fit_threads}"
            )
        if self.ensemble_size < 1:
            raise ValueError(f"ensemble_size must be >= 1, got {self.ensemble_size}")
        if not 0.0 <= self.val_fraction < 1.0:
            raise ValueError(f"val_fraction must be in [0, 1), got {self.val_fraction}")


@dataclass(frozen=True)
class FeedbackConfig:
    """Everything the callback does besides the network: windows, gate, labels, shaping."""

    window_len: int = 10  # steps per window; a window also ends where its episode ends
    short_windows: Literal["mask", "drop"] = (
        "mask"  # tail windows shorter than window_len: keep masked or drop
    )
    min_window_len: int = 2  # shorter tails are always dropped (a 1-step tail says little)
    label_budget: int | None = 200  # most labels asked over the run; None: unlimited (threshold mode only)
    gate: GateMode = (
        "budget"  # "budget": most uncertain windows at a rate that spends the budget; "threshold"
    )
    threshold: float = 0.01  # "threshold" mode: ask when window-return variance (label units^2) exceeds this
    budget_horizon: float = 0.5  # "budget" mode: spend the budget over this fraction of the run
    initial_fraction: float = 0.1  # "budget" mode: share of the budget allowed at the first gate
    uniform_fraction: float = 0.25  # share of each gate's picks drawn uniformly instead of by variance
    return_fraction: float = 0.0  # share of each gate's picks taken by the highest predicted window return
    # instead of by variance: the windows the model pays most for, where the agent is drawn and where an
    # over-estimate (a ridge the agent climbs and stays on) is corrected by a label; 0: none
    terminal_fraction: float = 0.0  # share of each gate's picks (at least one) kept for windows whose last
    # step ended the episode by termination, not a time limit (a goal reached, a fall), most uncertain first: the
    # rarest windows of a run, and the ones that fix Phi where episodes end, which under the potential form
    # decides whether ending the episode is worth more to the agent than stopping short of it. Four rooms
    # (RESULTS.md study 12), 0.25: the noise-free early budget 0.40 -> 0.77, but the headline condition 0.78 ->
    # 0.65 and 100 labels 0.36 -> 0.00 (labels the rest of the map then lacks), a noisy scorer no gain; 0: none
    terminal_first: int = 0  # the first this many windows whose last step ended the episode by termination
    # are asked whatever their variance, each at the first gate that sees it (within the schedule): a run's
    # first goal reached (or first fall) is where the model cannot extrapolate to. Four rooms: of 21 runs that
    # labelled no goal window, 20 ended at success 0 (RESULTS.md study 12); with 3, nearly every run labels two
    # or more, but success moves both ways, unsettled at five seeds (study 13). terminal_fraction's picks
    # count toward these. A resumed run counts them afresh; 0: none
    repeat_fraction: float = 0.0  # share of the windows asked that re-show one this run has labelled (drawn
    # uniformly, never one still waiting for a score), scored again to measure test-retest and inter-labeller
    # agreement (rp_callback.repeats); repeats count against label_budget
    repeat_min_delay: int = 20  # labels the run must be given after a window's latest label before it is
    # shown again (by anyone; 0: no wait), so a labeller does not score a window they still remember
    retrain_every: int = 10  # retrain the reward model once this many new labels have arrived ...
    retrain_growth: float = 0.0  # ... and the label set has grown by this share since the last fit (0.2:
    # fewer fits); once the whole label_budget is answered, its last labels are fitted at once, however few
    background_fit: bool | None = None  # fit in a child process while the agent trains, joined before the
    # next rollout is shaped: the inline run bit for bit. None: on for on-policy agents (PPO, A2C) with 2+
    # CPU cores; off-policy agents would join at their next step, so it cannot pay there
    fit_overlap: int = 0  # on-policy: rollouts a fit may run on past the next one before it is joined (0:
    # joined before the next rollout is shaped; 1: before the one after, so a fit in the child process has a
    # second rollout to finish in). Its model then shapes from that rollout on, the same rollout whether it
    # was fit in the child or inline, so the run is the same either way; each fit draws from a generator of
    # its own, seeded from the run's. No fit starts while another is in flight
    reset_agent: bool = False  # once the budget is spent and every label is in and fitted, re-initialise the
    # agent's networks and optimisers once (off-policy: keeping its re-shaped replay buffer; on-policy: from the
    # next rollout), so it learns from the finished reward rather than carrying what it learned, or a policy
    # that collapsed, while the reward was changing
    wait_for_labels: bool | None = (
        None  # while someone is labelling, hold the agent at a sync while more than
    )
    # label_lag asked windows are unanswered, so training never outruns them; None: on when people score
    label_lag: int = 10  # asked windows that may wait for an answer before the trainer waits too
    max_label_wait: float = 60.0  # seconds a sync waits for labels at most (then training goes on)
    labeller_idle: float = 120.0  # seconds without a label or a window on screen: nobody is labelling
    sync_every: int | None = (
        None  # env transitions between gate/label syncs; None: every rollout (PPO) or 1000
    )
    reward_scale: float = 0.1  # the agent sees r_env + reward_scale * r_hat / sigma(r_hat)
    normalize_reward: bool = True  # divide r_hat by its per-step std on labelled data (sigma above)
    optimism: float = 0.5  # potential form: Phi + optimism * ensemble std(Phi), a pull toward unknown states
    fit_examples: bool = False  # the run's example windows (the callback's examples=, each with the score it
    # deserves) are also labels the reward model is fit on, from labeller "examples", always on the training
    # side; they count against label_budget (the gate asks len(examples) fewer windows). An example of what
    # the best window looks like (one that reaches the goal) tells the model what no window of an agent
    # that has not yet found the goal can
    success_top: bool = False  # on-policy, potential form: a step that ends its episode in success
    # (info["is_success"] at termination, SB3's convention) is paid as if its next state's Phi were the highest
    # on the labelled states, so no ridge of a learned potential is worth more than finishing the task
    potential_discount: bool = False  # potential form, on-policy: pay gamma * Phi(s') - Phi(s) with the
    # agent's gamma, Phi measured from its highest value on labelled states and 0 after a step that ends the
    # episode (Ng et al. 1999), so a potential that peaks short of the goal cannot hold the agent there: the
    # env's reward alone decides which policy is best. Measured on four rooms it loses every seed, as the
    # sparse reward alone does: it removes the pull with the trap (RESULTS.md study 11). False: Phi(s') - Phi(s)
    reward_fade: float = 0.0  # on-policy: over this share of the run at its end the learned reward falls
    # linearly to 0, so the agent finishes on the env's reward alone and a learned potential that peaks short of
    # the goal stops holding it there. Four rooms (RESULTS.md study 13), 0.5: the same seeds solve and fail as
    # without it (an agent held near the goal does not explore to it once the pull is gone); 0: none
    explore: float = 0.0  # on-policy: a state-novelty bonus (rp_callback.explore) of about this many learned-
    # reward units per step at the start, paid for reaching states rare in the rollout; 0: none
    explore_horizon: float = 0.5  # ... falling linearly to 0 over this share of the run
    explore_k: int = 5  # ... the bonus is the distance to the k-th nearest next state of the rollout
    truth_key: str | None = "dense_reward"  # info key of the per-step truth (simulated scorers, diagnostics)
    nonfinite: Literal["skip", "raise"] = "skip"  # NaN/inf in a window: drop it (counted) or raise
    seed: int = 0  # seeds the ensemble's initialisation, bootstraps and the gate's uniform picks
    task: str = ""  # one line for the people scoring: what the agent should do (stored with the run)
    rubric: str = ""  # how to score a window, e.g. what one where the agent does not move deserves
    net: RewardNetConfig = field(default_factory=RewardNetConfig)

    def __post_init__(self) -> None:
        if self.window_len < 1:
            raise ValueError(f"window_len must be >= 1, got {self.window_len}")
        if self.label_budget is not None and self.label_budget < 1:
            raise ValueError(
                f"label_budget must be >= 1 (or None for no limit), got {self.label_budget}; "
                "to train on the env reward alone, do not attach the callback"
            )
        if self.gate not in ("budget", "threshold"):
            raise ValueError(f"gate must be 'budget' or 'threshold', got {self.gate!r}")
        if self.gate == "budget" and self.label_budget is None:
            raise ValueError("gate='budget' needs a label_budget; use gate='threshold' for an unlimited run")
        if not 0.0 <= self.uniform_fraction <= 1.0:
            raise ValueError(f"uniform_fraction must be in [0, 1], got {self.uniform_fraction}")
        if not 0.0 <= self.return_fraction <= 1.0 - self.uniform_fraction:
            raise ValueError(
                f"return_fraction must be in [0, 1 - uniform_fraction] = [0, {1.0 - self.uniform_fraction:g}], got "
                f"{self.return_fraction}: the uniform and the return-ranked picks are shares of one gate's picks"
            )
        if not 0.0 <= self.terminal_fraction <= 1.0:
            raise ValueError(
                f"terminal_fraction must be in [0, 1], got {self.terminal_fraction}: the share of each gate's picks "
                "kept for windows that end their episode by termination (e.g. 0.25)"
            )
        first = self.terminal_first
        if isinstance(first, bool) or not isinstance(first, numbers.Integral) or first < 0:
            raise ValueError(
                f"terminal_first must be a whole number of windows >= 0, got {first!r}: how many of the first "
                "windows that end their episode by termination to ask whatever their variance (e.g. 3; 0: none)"
            )
        if not 0.0 <= self.repeat_fraction <= 0.5:
            raise ValueError(
                f"repeat_fraction must be in [0, 0.5], got {self.repeat_fraction}: it is the share of the asked "
                "windows that re-show a labelled one (e.g. 0.1), and at least half must be new windows"
            )
        delay = self.repeat_min_delay
        if isinstance(delay, bool) or not isinstance(delay, numbers.Integral) or delay < 0:
            raise ValueError(
                f"repeat_min_delay must be a whole number of labels >= 0, got {delay!r}: how many labels the run "
                "must be given after a window's latest label before the window is shown again (0: no wait)"
            )
        if not 0.0 < self.budget_horizon <= 1.0:
            raise ValueError(f"budget_horizon must be in (0, 1], got {self.budget_horizon}")
        if self.short_windows not in ("mask", "drop"):
            raise ValueError(f"short_windows must be 'mask' or 'drop', got {self.short_windows!r}")
        if self.reset_agent and self.label_budget is None:
            raise ValueError("reset_agent waits for the label budget to be spent; set a label_budget")
        if self.label_lag < 0 or self.max_label_wait < 0:
            raise ValueError("label_lag and max_label_wait must be >= 0")
        if self.explore < 0 or not 0.0 < self.explore_horizon <= 1.0 or self.explore_k < 1:
            raise ValueError(
                f"explore must be >= 0 (got {self.explore}), explore_horizon in (0, 1] (got "
                f"{self.explore_horizon}) and explore_k >= 1 (got {self.explore_k})"
            )
        if not 0.0 <= self.reward_fade <= 1.0:
            raise ValueError(
                f"reward_fade must be in [0, 1], got {self.reward_fade}: the share of the run, at its end, over "
                "which the learned reward falls to 0 (e.g. 0.3; 0: never)"
            )
        if self.retrain_every < 1:
            raise ValueError(f"retrain_every must be >= 1, got {self.retrain_every}")
        if self.fit_overlap < 0:
            raise ValueError(f"fit_overlap must be >= 0 (rollouts), got {self.fit_overlap}")

    def with_overrides(self, **overrides: Any) -> FeedbackConfig:
        """A copy with some fields changed; keys of ``RewardNetConfig`` go to ``net``."""
        net_keys = {k for k in RewardNetConfig.__dataclass_fields__}
        net_over = {k: overrides.pop(k) for k in list(overrides) if k in net_keys}
        unknown = set(overrides) - set(FeedbackConfig.__dataclass_fields__)
        if unknown:
            raise TypeError(f"unknown option(s) {sorted(unknown)}; see FeedbackConfig and RewardNetConfig")
        cfg = replace(self, **overrides)
        return replace(cfg, net=replace(cfg.net, **net_over)) if net_over else cfg
