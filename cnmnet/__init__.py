"""cnmnet: CNMNet (occlusion-aware multi-view depth with Combined Normal Map constraints) in PyTorch."""

from cnmprep import __version__

__all__ = ["__version__"]
