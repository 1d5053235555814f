"""The part of the model's Predictor API that the node and the scorer rely on.

``model.Predictor`` satisfies this Protocol structurally; tests use a deterministic double that
does too. Keeping the seam this narrow lets the application be tested without torch.
"""

from __future__ import annotations

from typing import Protocol, runtime_checkable

import numpy as np
import numpy.typing as npt

#: Arm order of every (arms, ...) array, as in the model API.
ARM_NAMES: tuple[str, str] = ("left", "right")


@runtime_checkable
class PredictorLike(Protocol):
    """What the node needs from a world model (see ``model.Predictor``)."""

    @property
    def image_size(self) -> tuple[int, int]:
        """(H, W) of the frames the model takes and returns."""
        ...

    @property
    def max_frames(self) -> int:
        """The longest horizon T (frames, pose 0 included) the model predicts."""
        ...

    @property
    def name(self) -> str:
        """A short human-readable model name (shown in diagnostics)."""
        ...

    def predict(
        self,
        frame: npt.NDArray[np.uint8],
        instruction: str,
        poses: npt.NDArray[np.float64],
        grippers: npt.NDArray[np.float64],
        *,
        seed: int = 0,
        steps: int | None = None,
    ) -> npt.NDArray[np.uint8]:
        """frame (H, W, 3), poses (arms, T, 4, 4), grippers (arms, T) -> frames (T, H, W, 3)."""
        ...

    def predict_many(
        self,
        frame: npt.NDArray[np.uint8],
        instruction: str,
        poses: npt.NDArray[np.float64],
        grippers: npt.NDArray[np.float64],
        *,
        seed: int = 0,
        steps: int | None = None,
    ) -> npt.NDArray[np.uint8]:
        """poses (K, arms, T, 4, 4), grippers (K, arms, T) -> frames (K, T, H, W, 3)."""
        ...


def load_predictor(checkpoint: str, *, device: str, dtype: str,
                   threads: int | None = None, decoder: str = "full") -> PredictorLike:
    """Load ``model.Predictor`` from a checkpoint folder (torch is imported only here);
    ``threads``: PyTorch's CPU threads (process-wide), None leaves them as they are;
    ``decoder``: "full" (the VAE's) or "tiny" (the folder's tiny_decoder/)."""
    from dreamx_phi_ros.errors import DreamXError
    from model.errors import ModelError
    from model.predictor import Predictor

    check_device(device)
    try:
        predictor: PredictorLike = Predictor.from_checkpoint(checkpoint, device=device,
                                                             dtype=dtype, threads=threads,
                                                             decoder=decoder)
    except ModelError as error:
        raise DreamXError(f"cannot load the model from {checkpoint}: {error}") from error
    return predictor


def check_device(device: str) -> None:
    """Refuse a ``device`` torch cannot parse or cannot use here, before any weights load.

    Raises :class:`~dreamx_phi_ros.predictor.config.ConfigError` naming the parameter and value.
    """
    import torch

    from dreamx_phi_ros.predictor.config import ConfigError

    try:
        parsed = torch.device(device)
    except (RuntimeError, TypeError, ValueError) as error:
        raise ConfigError(f"parameter device={device!r}: not a torch device ({error}); expected "
                          "e.g. cpu, cuda or cuda:1") from error
    if parsed.type not in ("cpu", "cuda"):  # mps, xpu, ...: parsed, but this build may lack it
        try:
            torch.zeros(1).to(parsed)  # as the weights will be moved
        except (RuntimeError, AssertionError, ImportError) as error:
            first = str(error).splitlines()[0] if str(error) else type(error).__name__
            raise ConfigError(f"parameter device={device!r}: this torch build cannot use it "
                              f"({first}); use device cpu or cuda") from error
    if parsed.type != "cuda":
        return
    if not torch.cuda.is_available():
        build = f"torch {torch.__version__}" + ("" if torch.version.cuda else ", built without CUDA")
        raise ConfigError(f"parameter device={device!r}: CUDA is not available here ({build}); "
                          "use device cpu, or a machine and torch build with a CUDA GPU")
    count = torch.cuda.device_count()
    if parsed.index is not None and parsed.index >= count:
        raise ConfigError(f"parameter device={device!r}: this machine has {count} CUDA "
                          f"device(s), cuda:0 to cuda:{count - 1}")
