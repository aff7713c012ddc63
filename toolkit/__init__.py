"""A differentiable toolkit for neural fields and radiance fields, on PyTorch and kornia.

Compose the modules in your own code::

    from toolkit.cameras import Cameras
    from toolkit.rays import camera_rays, image_coordinates
    from toolkit.data import load_dataset, PixelRaySampler
    from toolkit.samplers import StratifiedSampler, PDFSampler
    from toolkit.fields import NeRFField, NeuralField2D
    from toolkit.models import query_field
    from toolkit.rendering import VolumeRenderer, volume_weights

or run the pipelines behind the ``toolkit`` command (``toolkit --help``). Value checks on inputs (NaN,
rigid poses, ``near <= far``) can be switched off in a hot loop: ``with toolkit.value_checks(False):``.
"""

from ._checks import value_checks

__version__ = "0.1.0"
__all__ = ["value_checks", "__version__"]
