"""The ``toolkit export`` command, kept importable here: it lives in :mod:`toolkit.export.commands`.

Example:
    >>> from toolkit.export_commands import register
    >>> register.__module__
    'toolkit.export.commands'
"""

from .export.commands import cameras_command, mesh_command, points_command, register, scene_box

__all__ = ["register", "scene_box", "mesh_command", "points_command", "cameras_command"]
