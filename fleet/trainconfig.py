"""The training configuration (`fleet train`'s options), without torch: the command checks them
before it loads torch, so that a mistake costs a fraction of a second, not an import."""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence

from fleet.errors import FleetError


@dataclasses.dataclass(frozen=True)
class TrainConfig:
    """The paper's set-up as defaults (22 000 graphs, batch 200, 40 epochs, seed 1215, D 20-100 %)."""

    robots: tuple[int, ...] = (10,)  # several sizes: each batch is drawn from one of them
    graphs: int = 22000
    epochs: int = 40
    batch: int = 200
    seed: int = 1215
    lr: float = 2e-3
    density: tuple[float, float] = (0.2, 1.0)
    cost: str = "uniform"  # the paper's learning results use random costs; fleets fly squared distances
    alpha: float = 0.9  # eq. 13
    beta: float = 0.8  # eq. 15
    matching: str = "rms"  # "paper" (eq. 14 as printed), "rms" or "none"
    row_ce: float = 0.0  # weight of a row-wise softmax cross-entropy on the logits (0: paper)
    labels: str = "hungarian"  # "hungarian" (paper) or "local": the L-hop optimum (what a robot can know)
    val_graphs: int = 500  # per training size, drawn with another seed
    init: str | None = None  # start from this model file's weights (same shapes; extra layers ignored)
    threads: int = 2

    def __post_init__(self) -> None:
        if self.matching not in ("paper", "rms", "none"):
            raise FleetError(f"matching must be paper, rms or none, got {self.matching!r}")
        if self.labels not in ("hungarian", "local"):
            raise FleetError(f"labels must be hungarian or local, got {self.labels!r}")
        if min(self.robots) < 2 or self.graphs < 1 or self.epochs < 0 or self.batch < 1:
            raise FleetError(f"invalid training configuration {self}")
        if not 0 <= self.alpha <= 1 or not 0 <= self.beta <= 1:
            raise FleetError("alpha and beta must lie in [0, 1]")

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, data: dict) -> TrainConfig:
        data = dict(data)
        data["robots"] = tuple(data.get("robots", (10,)))
        data["density"] = tuple(data.get("density", (0.2, 1.0)))
        return cls(**data)


def parse_sizes(text: str | Sequence[int]) -> tuple[int, ...]:
    if not isinstance(text, str):
        return tuple(int(v) for v in text)
    try:
        sizes = tuple(int(v) for v in text.split(",") if v.strip())
    except ValueError:
        raise FleetError(f"--robots takes team sizes like 10 or 5,10,20; got {text!r}") from None
    if not sizes:
        raise FleetError("--robots needs at least one team size")
    return sizes
