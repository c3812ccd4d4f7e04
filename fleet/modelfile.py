"""The model file: DGNN-GA weights with their configuration, as one `.npz` (no pickle).

Layout: `config` (JSON of ModelConfig), `meta` (JSON: how it was trained, its evaluation), and one
array `w:<name>` per parameter, named as in the torch module's state_dict. numpy reads it on a
drone without torch; torch reads it through `fleet.model.load_model`. It is loaded with
`allow_pickle=False`, so a model file cannot run code.
"""

from __future__ import annotations

import dataclasses
import json
import zipfile
from importlib import resources
from pathlib import Path

import numpy as np

from fleet.errors import FleetError
from fleet.modelconfig import ModelConfig

DEFAULT_MODEL = "default.npz"


class ModelFileError(FleetError):
    pass


@dataclasses.dataclass
class ModelFile:
    config: ModelConfig
    weights: dict[str, np.ndarray]
    meta: dict

    def save(self, path: str | Path) -> None:
        arrays = {f"w:{k}": np.asarray(v, dtype=np.float32) for k, v in self.weights.items()}
        arrays["config"] = np.array(json.dumps(self.config.to_dict()))
        arrays["meta"] = np.array(json.dumps(self.meta))
        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        with open(path, "wb") as fh:  # keep the exact name (np.savez would append .npz)
            np.savez_compressed(fh, **arrays)


def default_model_path() -> Path:
    return Path(str(resources.files("fleet") / "models" / DEFAULT_MODEL))


def shipped_models() -> dict[str, Path]:
    folder = Path(str(resources.files("fleet") / "models"))
    return {p.stem: p for p in sorted(folder.glob("*.npz"))}


def read_model_file(path: str | Path | None = None) -> ModelFile:
    """Read a model file; None means the model shipped with the package."""
    path = default_model_path() if path is None else Path(path)
    if not path.exists():
        raise ModelFileError(f"no such model file: {path}")
    try:
        with np.load(path, allow_pickle=False) as data:
            if "config" not in data.files:
                raise ModelFileError(f"{path} is not a fleet model file (no 'config' entry)")
            config = ModelConfig.from_dict(json.loads(str(data["config"])))
            meta = json.loads(str(data["meta"])) if "meta" in data.files else {}
            weights = {k[2:]: data[k].astype(np.float64) for k in data.files if k.startswith("w:")}
    except ModelFileError:
        raise
    except (OSError, ValueError, KeyError, zipfile.BadZipFile, json.JSONDecodeError, TypeError) as exc:
        raise ModelFileError(f"{path} is not a readable fleet model file ({exc})") from None
    return ModelFile(config, weights, meta)


def model_family(model: ModelFile) -> str:
    """The cost family a model was trained on (its training configuration's `cost`)."""
    return str(model.meta.get("train_config", {}).get("cost", "sqdist"))


_NOTICED: set = set()


def model_for_rounds(rounds: int, family: str | None = "sqdist") -> Path:
    """The shipped model trained for this many rounds on this cost family ("default" first).

    `family` is an instance file's `cost_family`; a missing (None) or unknown one falls back to the
    squared-distance models with a notice on stderr.
    """
    from fleet.instances import COST_FAMILIES

    if family not in COST_FAMILIES:
        if family not in _NOTICED:  # once per process and family, not once per batch
            import sys

            _NOTICED.add(family)
            what = "no cost_family" if family is None else f"an unknown cost_family {family!r}"
            print(f"fleet: the instances have {what}; using the squared-distance (sqdist) model", file=sys.stderr)
        family = "sqdist"
    found: dict[int, list] = {}
    for name, path in shipped_models().items():
        model = read_model_file(path)
        if model_family(model) == family:
            found.setdefault(model.config.rounds, []).append((name != "default", name, path))
    if rounds not in found:
        have = ", ".join(str(r) for r in sorted(found)) or "none"
        raise ModelFileError(f"no shipped DGNN-GA model for L = {rounds} rounds and {family} costs (shipped: "
                             f"L = {have}); train one with `fleet train --rounds {rounds} --cost {family}` and "
                             f"pass --checkpoint")
    return sorted(found[rounds])[0][2]
