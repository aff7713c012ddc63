"""A differentiable toolkit for neural fields and radiance fields, on PyTorch and kornia.

Compose the modules in your own code::

    from toolkit.cameras import Cameras
    from toolkit.rays import camera_rays
    from toolkit.data import load_dataset, PixelRaySampler
    from toolkit.samplers import StratifiedSampler, PDFSampler
    from toolkit.fields import NeRFField, NeuralField2D
    from toolkit.rendering import VolumeRenderer, volume_weights

or run the pipelines behind the ``toolkit`` command (``toolkit --help``).
"""

__version__ = "0.1.0"
