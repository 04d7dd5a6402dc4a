"""What a training run keeps between epochs, the same for both heads: the history, the last and the best
checkpoints (safetensors), the state file a resumed run starts from."""

from __future__ import annotations

import json

from safetensors.torch import load_file, save_file

from vpr.log import logger


class Checkpointed:
    """A run with `dir`, `conf` and `state` ({epoch, best, untrained, history}); `trained()` is the module
    whose weights are checkpointed. The best epoch is the one with the highest validation R@1, then R@5."""

    def trained(self):
        raise NotImplementedError

    def load_state(self) -> bool:
        """The state of an interrupted run (a fresh one otherwise) and its last checkpoint loaded into
        the trained module; whether there was one."""
        state_path, ckpt = self.dir / "state.json", self.dir / "last.safetensors"
        fresh = {"epoch": 0, "best": None, "history": []}
        self.state = json.loads(state_path.read_text()) if state_path.is_file() else fresh
        if not ckpt.is_file():
            return False
        self.trained().load_state_dict(load_file(ckpt))
        logger.info("resuming from %s at epoch %d", ckpt, self.state["epoch"])
        return True

    def save_extra(self) -> None:
        """What else a run keeps at each epoch (the pyramid head: its optimiser)."""

    def checkpoint(self, epoch: int, loss: float, r: dict, seconds: float) -> bool:
        """Save the last checkpoint and the state, and the best one when it improved (returned)."""
        self.state["history"].append(
            {"epoch": epoch, "loss": loss, "val_recall@1": r["recall@1"], "val_recall@5": r["recall@5"]}
        )
        self.state["history"][-1]["seconds"] = round(seconds, 1)
        save_file(self.trained().state_dict(), self.dir / "last.safetensors")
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
