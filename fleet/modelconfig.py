"""DGNN-GA hyperparameters and the named variants. No torch here: the agent on a drone reads
these without importing torch."""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

# The cost comparison with a neighbour is clipped to this many nats either way: a neighbour
# e^4 times cheaper or dearer for a goal is as good as "much cheaper" or "much dearer".
COMPARE_CLIP = 4.0
# A claim score is clipped to this either way before its softmax: exp stays finite in float32 without
# a shift by each row's largest (what a robot's own scores reach is far inside it).
CLAIM_CLIP = 60.0


@dataclasses.dataclass(frozen=True)
class ModelConfig:
    """Hyperparameters of one DGNN-GA model; mirrored by the files in configs/model/."""

    features: int = 32  # F: small enough for < 0.1 ms per robot round, large enough to learn
    rounds: int = 5  # L: layers = communication rounds
    edges_per_robot: int = 5  # K: each robot keeps its K cheapest goals (local pruning; docs/model.md)
    message_linear: bool = False  # ablation MFLinear: phi_ac1, phi_ac3 are one linear layer
    update_linear: bool = False  # ablation UFLinear: phi_ac2, phi_gc, phi_eu are one linear layer
    edge_features: str = "cost"  # "cost": c_ij / cost_scale (paper); "local": scale-free row features
    # ACC aggregation: "mean" (paper); "meanmax" (mean and max over the neighbours); "meanatt" (mean
    # and attention: robot i weighs what each neighbour published for goal j by a softmax of
    # (W_q h_ij^e) . H_kj, computed from its own edge embedding and the message, no extra bytes)
    aggregate: str = "mean"
    compare_costs: bool = False  # ACC messages also carry log-costs; receivers compare with their own
    cost_scale: float = 1.0  # fleet-wide constant dividing costs for edge_features="cost"
    residual: bool = False  # h <- h + phi(...) for h^r, h^g, h^e in every layer (deeper stacks train)
    norm: bool = False  # parameter-free layer norm of each robot's own vectors after every update
    # ACC also weighs the neighbours' claims on each goal: robot k's claim on goal j is the softmax
    # over k's kept goals of a learned score of what k published (its H_edges), so a receiver computes
    # it from the message; robot i reads its own claim, the claims of its neighbours on the goal
    # (summed, summed over the cheaper ones, the largest). An auction's demand, learned; no extra bytes.
    # The number of such scores (heads); 0: none. (A model file's `true` is one head.)
    claims: int = 0
    # The hidden width of every phi (Linear-ReLU-Linear); 0: F (the paper). Wider phis cost compute on
    # each robot, not bytes: the message carries F-wide vectors whatever this is.
    hidden: int = 0

    def __post_init__(self) -> None:
        if self.edge_features not in ("cost", "local"):
            raise ValueError(f"edge_features must be 'cost' or 'local', got {self.edge_features!r}")
        if self.aggregate not in ("mean", "meanmax", "meanatt"):
            raise ValueError(f"aggregate must be 'mean', 'meanmax' or 'meanatt', got {self.aggregate!r}")
        if isinstance(self.claims, bool):
            object.__setattr__(self, "claims", int(self.claims))
        if not isinstance(self.claims, int) or self.claims < 0:
            raise ValueError(f"claims must be a whole number of heads >= 0, got {self.claims!r}")
        if self.claims and not self.compare_costs:
            raise ValueError("claims needs compare_costs (the cheaper neighbours are told by their log-costs)")
        if self.hidden < 0:
            raise ValueError(f"hidden must be >= 0 (0: the F features), got {self.hidden!r}")
        if self.features < 1 or self.rounds < 0 or self.edges_per_robot < 1 or self.cost_scale <= 0:
            raise ValueError(f"invalid model configuration {self}")

    @property
    def hidden_width(self) -> int:
        return self.hidden or self.features

    @property
    def edge_inputs(self) -> int:
        return 1 if self.edge_features == "cost" else 5

    @property
    def compare_inputs(self) -> int:
        return 4 if self.compare_costs else 0

    @property
    def claim_inputs(self) -> int:
        return 4 * self.claims

    @property
    def acc_width(self) -> int:
        return self.features * (1 if self.aggregate == "mean" else 2) + self.compare_inputs + self.claim_inputs

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, data: dict) -> ModelConfig:
        known = {f.name for f in dataclasses.fields(cls)}
        unknown = set(data) - known
        if unknown:
            raise ValueError(f"unknown model configuration keys: {sorted(unknown)}")
        return cls(**data)

    @classmethod
    def from_file(cls, path: str | Path) -> ModelConfig:
        return cls.from_dict(json.loads(Path(path).read_text()))


# The named variants. "paper" is section IV as published; the ablations are section V-D.
VARIANTS: dict[str, ModelConfig] = {
    "paper": ModelConfig(),
    "paper-mflinear": ModelConfig(message_linear=True),
    "paper-uflinear": ModelConfig(update_linear=True),
    "paper-mfulinear": ModelConfig(message_linear=True, update_linear=True),
    "fleet": ModelConfig(edges_per_robot=8, edge_features="local", aggregate="mean", compare_costs=True),
    # The fleet model of issue 8: "fleet" with residual updates (h <- h + phi(...)), which trained
    # faster in every team size in our trials; per-vector layer norm (norm=True) trained slower.
    # Message: 8 x (32 + 2) x 4 + 100 = 1188 B per round.
    "fleet-res": ModelConfig(edges_per_robot=8, edge_features="local", aggregate="mean", compare_costs=True,
                             residual=True),
    # Attention over the neighbours beside the mean (issue 8, session 3): the mean averages away the
    # one neighbour whose claim on a goal matters; the same 1188 B message. "fleet-att" is "fleet"
    # with it (so that it warm-starts from a fleet model, computing the same at first), and
    # "fleet-res-att" is "fleet-res" with it.
    "fleet-att": ModelConfig(edges_per_robot=8, edge_features="local", aggregate="meanatt", compare_costs=True),
    "fleet-res-att": ModelConfig(edges_per_robot=8, edge_features="local", aggregate="meanatt", compare_costs=True,
                                 residual=True),
    # "fleet-res" with the neighbours' claims in ACC (issue 8, session 8): the same message. At an
    # equal budget (4,000 graphs x 6 epochs) it decoded 62.5 % right at N = 50 where "fleet" did 48.7.
    "fleet-claims": ModelConfig(edges_per_robot=8, edge_features="local", aggregate="mean", compare_costs=True,
                                residual=True, claims=1),
    # The same with three claim scores a robot (three softmaxes over its row): 4,000 graphs x 6 epochs
    # decoded 66.3 % right at N = 50 where one score did 62.5 (two: 64.3).
    "fleet-claims3": ModelConfig(edges_per_robot=8, edge_features="local", aggregate="mean", compare_costs=True,
                                 residual=True, claims=3),
}

# Each phi of the paper, with its input width as a multiple of F (plus extra scalars) and its kind.
# "message" and "update" are the two families the ablations linearize.
PHI_KINDS = {"ac1": "message", "ac3": "message", "ac2": "update", "gc": "update", "eu": "update"}


