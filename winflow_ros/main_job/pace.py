"""The main job's progress line: env steps, episode, phase, return, losses, the phase's rate and the run's ETA."""
from __future__ import annotations

from winflow_common.graph import EpisodeRecord
from winflow_common.progress import duration

# Dual training runs several times slower than the warm-up (uniform actions, G trains alone): measured
# 350 vs 44-63 env steps/s (README) and 115 vs 14 beside other jobs, so about 1/7 of the warm-up's rate.
DUAL_SLOWDOWN = 7.0


class PhaseClock:
    """Env steps per second within the current phase, for the progress line's rate and ETA.

    The phases run at very different rates (uniform warm-up actions train only G), so a rate over the
    whole run misjudges the rest of it.
    """

    def __init__(self) -> None:
        self.phase: str | None = None
        self._start: tuple[float, int] = (0.0, 0)

    def rate(self, episode: EpisodeRecord, now: float) -> float | None:
        """The current phase's rate after this episode; None until the phase has two episodes."""
        if episode.phase != self.phase:
            self.phase, self._start = episode.phase, (now, episode.env_steps)
            return None
        started, steps = self._start
        return (episode.env_steps - steps) / (now - started) if now > started else None


def whole_run_eta(episode: EpisodeRecord, steps: int, warmup_steps: int, rate: float) -> tuple[float, str]:
    """Seconds left in the whole run at the current phase's rate, and what the estimate rests on.

    In the warm-up the dual steps still to come are counted at rate / DUAL_SLOWDOWN; in dual training
    at the dual rate (which includes the evaluation rounds' time).
    """
    left = max(0, steps - episode.env_steps)
    if episode.phase == "dual":
        return left / rate, "at the dual-phase rate"
    warmup_left = min(left, max(0, warmup_steps - episode.env_steps))
    dual_left = left - warmup_left
    return (warmup_left / rate + dual_left * DUAL_SLOWDOWN / rate,
            f"dual phase estimated at 1/{DUAL_SLOWDOWN:g} of this rate")


def progress_line(episode: EpisodeRecord, steps: int, rate: float | None, warmup_steps: int = 0) -> str:
    """One progress line after `episode` of a run of `steps` env steps."""
    losses = " ".join(f"{k} {v:.3g}" for k, v in episode.losses.items() if v is not None and k.endswith("loss"))
    if not rate:
        pace = "rate: measuring"
    else:
        eta, basis = whole_run_eta(episode, steps, warmup_steps, rate)
        pace = f"{rate:.0f} steps/s ({episode.phase}) | eta {duration(eta)} for the whole run ({basis})"
    return (f"[main_job] {episode.env_steps}/{steps} env steps | episode {episode.episode} | "
            f"phase {episode.phase}{' (evaluation)' if episode.evaluation else ''} | "
            f"return {episode.episode_return:.2f} | {losses} | {pace}")
