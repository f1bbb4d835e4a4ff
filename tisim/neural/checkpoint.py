"""Training checkpoints (``train_state.pt``): written atomically, read without pickle, refused when
damaged (its own sha256 over the state's bytes: a flipped bit in a stored weight is caught), foreign
or non-finite."""

from __future__ import annotations

import hashlib
import io
import json
from pathlib import Path

import torch

from ..core.files import atomic_write
from ..errors import TrainingError, environment_fault

__all__ = ["Checkpoint", "TrainingError"]





def _finite_state(state: dict) -> bool:
    return all(torch.isfinite(v).all() for v in state.values() if torch.is_tensor(v) and v.is_floating_point())


class Checkpoint:
    """``train_state.pt``: model, optimiser, scheduler, epoch, history and RNG after an epoch.

    Written atomically (a run killed mid-write leaves the previous checkpoint); read with
    ``weights_only=True`` (no pickle executed); a checkpoint of another dataset or
    configuration, a damaged one, or one with non-finite weights is refused with what to do.
    """

    def __init__(self, path: str | Path, *, fingerprint: str, config: str) -> None:
        self.path, self.fingerprint, self.config = Path(path), fingerprint, config

    def save(self, trainer) -> None:
        state = {"model": trainer.model.state_dict(), "optimizer": trainer.optimizer.state_dict(),
                 "scheduler": trainer.scheduler.state_dict(), "epoch": trainer.epoch,
                 "history": json.dumps(trainer.history), "fingerprint": self.fingerprint, "config": self.config,
                 "rng": torch.get_rng_state()}
        buffer = io.BytesIO()
        torch.save(state, buffer)
        payload = buffer.getvalue()
        sealed = {"state": torch.frombuffer(bytearray(payload), dtype=torch.uint8),
                  "sha256": hashlib.sha256(payload).hexdigest()}
        atomic_write(self.path, lambda tmp: torch.save(sealed, tmp))

    def restore(self, trainer) -> bool:
        """Load into ``trainer``; False when there is no checkpoint yet."""
        if not self.path.exists():
            return False
        remedy = f"remove {self.path} to start this training again, or use another --out"
        try:
            sealed = torch.load(self.path, map_location=trainer.device, weights_only=True)
            if "sha256" not in sealed and "fingerprint" in sealed:  # written before the seal: taken as it is
                state, digest_ok = sealed, True
            else:
                payload = sealed["state"].cpu().numpy().tobytes()
                digest_ok = hashlib.sha256(payload).hexdigest() == sealed["sha256"]
                if digest_ok:
                    state = torch.load(io.BytesIO(payload), map_location=trainer.device, weights_only=True)
            if digest_ok:
                fingerprint, config = state["fingerprint"], state["config"]
        except Exception as error:  # torch raises many kinds for a truncated or foreign file
            raise environment_fault(error, self.path) or TrainingError(
                f"{self.path} is damaged ({type(error).__name__}); {remedy}") from None
        if not digest_ok:
            raise TrainingError(f"{self.path} does not match its own sha256 (a changed or damaged file); {remedy}")
        if fingerprint != self.fingerprint or config != self.config:
            raise TrainingError(f"{self.path} belongs to another dataset or configuration; {remedy}")
        if not _finite_state(state["model"]):
            raise TrainingError(f"{self.path} holds non-finite weights; {remedy}")
        try:
            trainer.model.load_state_dict(state["model"])
            trainer.optimizer.load_state_dict(state["optimizer"])
            trainer.scheduler.load_state_dict(state["scheduler"])
            trainer.epoch, trainer.history = int(state["epoch"]), json.loads(state["history"])
            torch.set_rng_state(state["rng"])
        except (KeyError, RuntimeError, ValueError, TypeError) as error:
            raise TrainingError(f"{self.path} does not fit this model ({type(error).__name__}); {remedy}") from None
        return True
