"""When a robot whose vehicle came back is offered to its fleet again: a hold with back-off.

A robot whose vehicle is lost withdraws its ready token and the others re-plan its goal; when the
vehicle is back it declares the token again and the others re-plan it in. A link at the edge of
its range, or a vehicle starved of CPU, comes and goes every few seconds, and each return and each
loss would cost the whole fleet a re-plan. So a vehicle must stay usable for `hold` s before its
robot is offered again, and a loss soon after an offer (within `window` s) doubles the next hold,
up to `hold_max`: a flapping vehicle is offered less and less often, a steady one at once.

Pure: the caller passes the times (time.monotonic() in the agent), so tests drive it without clocks.
"""

from __future__ import annotations

import dataclasses

DEFAULT_HOLD = 2.0  # s a returned vehicle must stay usable (the fleet config's reassign.rejoin_hold)
HOLD_MAX = 60.0  # s: the longest a flapping vehicle's hold grows
FLAP_WINDOW = 60.0  # s after an offer within which a loss counts as a flap


@dataclasses.dataclass
class RejoinGate:
    hold: float = DEFAULT_HOLD  # the first hold, s (0: offer as soon as the vehicle is usable)
    hold_max: float = HOLD_MAX
    window: float = FLAP_WINDOW
    current: float = dataclasses.field(init=False)  # the hold that applies now
    usable_since: float | None = dataclasses.field(default=None, init=False)
    offered_at: float | None = dataclasses.field(default=None, init=False)
    flaps: int = dataclasses.field(default=0, init=False)  # losses within `window` of an offer, in a row

    def __post_init__(self) -> None:
        self.current = self.hold

    def lost(self, now: float) -> None:
        """The robot left the fleet for want of its vehicle (or of a position)."""
        if self.offered_at is not None and now - self.offered_at < self.window:
            self.flaps += 1
            self.current = min(self.hold_max, self.current * 2)
        else:
            self.flaps, self.current = 0, self.hold
        self.usable_since = None

    def unusable(self) -> None:
        """The vehicle is not usable now: a streak of usable checks starts again."""
        self.usable_since = None

    def usable(self, now: float) -> bool:
        """The vehicle is usable now. True when the robot should be offered to the fleet again (the
        vehicle has stayed usable for the hold); the caller offers it once."""
        if self.usable_since is None:
            self.usable_since = now
        if now - self.usable_since < self.current:
            return False
        self.offered_at, self.usable_since = now, None
        return True

    def left(self, now: float) -> float:
        """Seconds until an offer if the vehicle stays usable."""
        since = now if self.usable_since is None else self.usable_since
        return max(0.0, self.current - (now - since))
