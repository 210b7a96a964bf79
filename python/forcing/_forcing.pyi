"""Type stubs of the Rust extension (python/src/)."""

from collections.abc import Mapping, Sequence
from os import PathLike
from typing import Any

import numpy as np
import numpy.typing as npt
from typing_extensions import TypeAlias

__version__: str

_Path: TypeAlias = str | PathLike
_F32: TypeAlias = npt.NDArray[np.float32]
_I32: TypeAlias = npt.NDArray[np.int32]
_Ints: TypeAlias = npt.NDArray[np.int32] | npt.NDArray[np.int64]
_Names: TypeAlias = str | Sequence[str] | None

def load(path: _Path, device: str = "auto") -> Model: ...

class AnomalyScores:
    score: _F32
    """[B, T, M] float32 anomaly scores."""
    argmax: _I32
    """[B, 2] int32: (t, m) of each window's highest score."""

class Model:
    def __init__(self, path: _Path, device: str = "auto") -> None: ...
    @property
    def config(self) -> dict[str, Any]: ...
    @property
    def modalities(self) -> list[tuple[str, int, str]]: ...
    @property
    def format(self) -> str: ...
    @property
    def device(self) -> str: ...
    def stats(self) -> dict[str, _F32]: ...
    def eval(self, x: _F32, levels: _Ints) -> tuple[_F32, _F32]: ...
    def sample(
        self,
        x: _F32,
        block: _Ints | None = None,
        mode: str | None = None,
        history: int | None = None,
        future: int | None = None,
        steps: int = 50,
        eta: float = 0.0,
        clip: float | str | None = None,
        levels: _Ints | None = None,
        noise: _F32 | None = None,
        seed: int = 0,
        missing: _Names = None,
        target: _Names = None,
        min_sigma: float = 0.0,
    ) -> _F32: ...
    def anomaly(
        self,
        x: _F32,
        levels: Sequence[int] = (50, 150, 300),
        scoring: str = "sweep",
        samples: int = 1,
        seed: int = 0,
        noise: _F32 | None = None,
    ) -> AnomalyScores: ...

class Tokenizer:
    def __init__(self, path: _Path) -> None: ...
    @property
    def latent_dim(self) -> int: ...
    @property
    def config(self) -> dict[str, Any]: ...
    def encode(self, points: _F32) -> _F32: ...
    def decode(self, z: _F32, points: int | None = None, seed: int = 0) -> _F32: ...

class ImageTokenizer:
    def __init__(self, path: _Path) -> None: ...
    @property
    def latent_dim(self) -> int: ...
    @property
    def frame(self) -> tuple[int, int, int]: ...
    def encode(self, frames: _F32) -> _F32: ...
    def decode(self, z: _F32) -> _F32: ...

class Policy:
    def __init__(
        self,
        checkpoint: _Path,
        tokenizer: _Path | Tokenizer | Sequence[_Path | Tokenizer] | None = None,
        device: str = "auto",
        history: int | None = None,
        future: int | None = None,
        execute: int | None = None,
        steps: int | None = None,
        eta: float | None = None,
        min_sigma: float | None = None,
        seed: int = 0,
        clip: float | None = 3.0,
        noisy: Mapping[str, int] | None = None,
    ) -> None: ...
    def reset(self) -> None: ...
    def act(self, obs: Mapping[str, _F32 | None]) -> _F32: ...
    @property
    def latency(self) -> dict[str, float]: ...
    @property
    def device(self) -> str: ...

class Dataset:
    def __init__(self, path: _Path) -> None: ...
    @property
    def modalities(self) -> list[tuple[str, int, str]]: ...
    @property
    def images(self) -> dict[str, tuple[int, int, int, bool]]: ...
    @property
    def episodes(self) -> int: ...
    @property
    def steps(self) -> int: ...
    @property
    def dim(self) -> int: ...
    @property
    def rate_hz(self) -> float: ...
    def stats(self) -> dict[str, dict[str, _F32]]: ...
    def windows(
        self, T: int, stride: int | None = None
    ) -> tuple[_F32, npt.NDArray[np.int64], npt.NDArray[np.uint64]]: ...

class InsertionEnv:
    def __init__(
        self,
        seed: int = 0,
        pc_noise: float = 0.0,
        pc_distractors: int = 0,
        pc_occlusion: float = 0.0,
        no_wrench: bool = False,
        max_steps: int = 200,
        rgb: tuple[int, int] | None = None,
        rgb_color: float = 0.0,
        rgb_distractors: int = 0,
        rgb_occlusion: float = 0.0,
    ) -> None: ...
    def reset(self, seed: int | None = None) -> dict[str, _F32]: ...
    def step(
        self, action: _F32 | Sequence[float]
    ) -> tuple[dict[str, _F32], float, bool, dict[str, Any]]: ...
    @property
    def scene(self) -> int | None: ...
