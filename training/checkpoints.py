"""What a training run keeps between epochs, the same for both heads: the history, the last and the best
checkpoints (safetensors), the state file a resumed run starts from."""

from __future__ import annotations

import json

import numpy as np
from safetensors.torch import load_file, save_file

from vpr.errors import ConfigError
from vpr.log import logger

# what each file of a run folder must hold, by field and type (a damaged folder: one line naming both)
FIELDS = {
    "state.json": {"epoch": int, "best": (dict, type(None)), "history": list, "conf": dict},
    "run.json": {"dataset": str, "trained_on": list},
}


def run_file(run_dir, name: str, *more: str) -> dict:
    """A run folder's JSON file, checked: ConfigError naming the file and the field when it is missing,
    not JSON, or lacks a field it must have (FIELDS, and the more ones a reader needs)."""
    path = run_dir / name
    if not path.is_file():
        raise ConfigError(f"{path}: missing (not a training run, or one that never started: see `vpr train`)")
    try:
        data = json.loads(path.read_text())
    except (OSError, UnicodeDecodeError, ValueError) as exc:
        raise ConfigError(f"{path}: unreadable ({str(exc).splitlines()[0]})") from None
    if not isinstance(data, dict):
        raise ConfigError(f"{path}: must be a JSON object")
    need = {**FIELDS.get(name, {}), **{f: object for f in more}}
    for field, kind in need.items():
        if field not in data:
            hint = (
                " (the run did not finish: `vpr train --out` with this folder resumes it)"
                if field in more
                else ""
            )
            raise ConfigError(f"{path}: no field {field!r}{hint}")
        if not isinstance(data[field], kind) or (kind is int and isinstance(data[field], bool)):
            raise ConfigError(f"{path}: field {field!r} has the wrong type ({type(data[field]).__name__})")
    if name == "state.json" and data["epoch"] < 0:
        raise ConfigError(f"{path}: field 'epoch' must be 0 or more, got {data['epoch']}")
    return data


def load_optimizer(opt, path) -> None:
    """An optimiser's saved state (Adam's moments) into opt; ConfigError naming the file when it is
    damaged or not this run's (delete it to resume with a fresh optimiser)."""
    import torch

    try:
        opt.load_state_dict(torch.load(path, weights_only=True))
    except Exception as exc:  # noqa: BLE001 - torch's unpickler and load_state_dict raise their own types
        why = str(exc).splitlines()[0][:160] if str(exc) else type(exc).__name__
        raise ConfigError(
            f"{path}: not this run's optimiser state ({why}); delete it to resume with a fresh optimiser"
        ) from None


def load_hard_negatives(path) -> dict:
    """The miner's hardest negatives of the last epoch ({query: [database positions]}); ConfigError naming
    the file when it is damaged (delete it: the next epoch mines afresh)."""
    try:
        hard = json.loads(path.read_text())
        if not isinstance(hard, dict):
            raise TypeError("not a JSON object")
        return {int(q): np.asarray(v, np.int64).reshape(-1) for q, v in hard.items()}
    except (OSError, UnicodeDecodeError, ValueError, TypeError, OverflowError) as exc:
        raise ConfigError(
            f"{path}: unreadable ({str(exc).splitlines()[0][:160]}); delete it (the next epoch mines afresh)"
        ) from None


def load_weights(module, path) -> None:
    """A safetensors checkpoint into module; ConfigError naming the file when it is missing, damaged or
    not this model's."""
    if not path.is_file():
        raise ConfigError(f"{path}: missing (the run has no checkpoint yet)")
    try:
        module.load_state_dict(load_file(path))
    except Exception as exc:  # noqa: BLE001 - safetensors and torch raise their own types
        raise ConfigError(
            f"{path}: not a checkpoint of this model ({str(exc).splitlines()[0][:200]})"
        ) from None


class Checkpointed:
    """A run with `dir`, `conf`, `miner` and `state` ({epoch, best, untrained, history}); `trained()` is the module
    whose weights are checkpointed. The best epoch is the one with the highest validation R@1, then R@5."""

    def trained(self):
        raise NotImplementedError

    def load_state(self) -> bool:
        """The state of an interrupted run (a fresh one otherwise) and its last checkpoint loaded into
        the trained module; whether there was one."""
        state_path, ckpt = self.dir / "state.json", self.dir / "last.safetensors"
        fresh = {"epoch": 0, "best": None, "history": []}
        self.state = run_file(self.dir, "state.json") if state_path.is_file() else fresh
        if not ckpt.is_file():
            return False
        load_weights(self.trained(), ckpt)
        mined = self.dir / "miner.json"
        if mined.is_file():  # the hardest negatives of the last epoch, per query
            self.miner.previous_hard = load_hard_negatives(mined)
        logger.info("resuming from %s at epoch %d", ckpt, self.state["epoch"])
        return True

    def epoch_rng(self, epoch: int) -> np.random.Generator:
        """The epoch's query order, and the miner's sampling reseeded for it: each epoch's randomness a
        function of the seed and its number only, so a resumed run repeats an uninterrupted one."""
        self.miner.rng = np.random.default_rng([self.conf["seed"], epoch, 1])
        return np.random.default_rng([self.conf["seed"], epoch])

    def save_extra(self) -> None:
        """What else a run keeps at each epoch (the pyramid head: its optimiser)."""

    def after_epochs(self) -> None:
        """What a run fits once its best epoch is known (the pyramid head: a learned whitening)."""

    def checkpoint(self, epoch: int, loss: float, r: dict, seconds: float) -> bool:
        """Save the last checkpoint and the state, and the best one when it improved (returned)."""
        self.state["history"].append(
            {"epoch": epoch, "loss": loss, "val_recall@1": r["recall@1"], "val_recall@5": r["recall@5"]}
        )
        self.state["history"][-1]["seconds"] = round(seconds, 1)
        save_file(self.trained().state_dict(), self.dir / "last.safetensors")
        hard = {str(q): v.tolist() for q, v in self.miner.previous_hard.items()}
        (self.dir / "miner.json").write_text(json.dumps(hard))
        self.save_extra()
        best = self.state["best"]
        better = (r["recall@1"], r["recall@5"]) > (best["recall@1"], best["recall@5"])
        if better:
            self.state["best"] = {"epoch": epoch, **r}
            save_file(self.trained().state_dict(), self.dir / "best.safetensors")
        self.state["epoch"] = epoch
        self.save_state()
        return better

    def save_state(self) -> None:
        (self.dir / "state.json").write_text(json.dumps({**self.state, "conf": self.conf}, indent=2))
