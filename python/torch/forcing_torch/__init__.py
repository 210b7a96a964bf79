"""forcing's models as PyTorch modules (`denoiser/1`, fused, `fdp/1`), the
MDF objective and DDIM sampler, DDP training and ONNX export; files are
read and written exactly as the Rust engine reads and writes them."""

from .checkpoint import CheckpointError, load, save
from .config import Config, ConfigError
from .denoiser import Denoiser
from .fdp import Fdp
from .rng import Rng
from .sampler import sample


def from_checkpoint(path):
    """The model of a forcing checkpoint: a `Denoiser` or an `Fdp`."""
    return load(path)


def save_checkpoint(model, path):
    save(model, path)


def export_onnx(ck, path, **kw):
    """See `forcing_torch.export.export_onnx`."""
    from .export import export_onnx as run

    return run(ck, path, **kw)


__all__ = [
    "CheckpointError", "Config", "ConfigError", "Denoiser", "Fdp", "Rng", "export_onnx",
    "from_checkpoint", "load", "sample", "save", "save_checkpoint",
]
