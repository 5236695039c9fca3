"""FS-I2P: image-to-point-cloud registration (Focus-Sweep Mamba interaction) in pure PyTorch.

Conventions (docs/conventions.md): pixels are (u=x, v=y); K is 3x3; a ``transform`` maps cloud coordinates to
camera coordinates (p_cam = R p + t); depth is metres in memory.
"""

__version__ = "0.1.0"

from fsi2p.errors import FsI2PError  # noqa: E402

__all__ = ["FsI2PError", "__version__"]
