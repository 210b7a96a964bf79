"""forcing: Multimodal Diffusion Forcing for robot trajectories, from Python.

A thin layer over the Rust engine (PyO3): numpy arrays in and out, float32,
shapes as in docs/SPEC.md section 7. Every computation runs in the engine,
with the GIL released; every engine error is raised with the engine's
one-line message (``OSError`` for a file that cannot be read, ``ValueError``
for anything else).

    import forcing
    m = forcing.load("assets/demo/denoiser.safetensors", device="cpu")
    pol = forcing.Policy("assets/demo/denoiser.safetensors",
                         tokenizer="assets/demo/tokenizer.safetensors")
"""

from . import task
from ._forcing import (
    AnomalyScores,
    Dataset,
    ImageTokenizer,
    Model,
    Policy,
    Tokenizer,
    __version__,
    load,
)

__all__ = [
    "AnomalyScores",
    "Dataset",
    "ImageTokenizer",
    "Model",
    "Policy",
    "Tokenizer",
    "__version__",
    "load",
    "task",
]
