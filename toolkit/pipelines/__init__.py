"""End-to-end jobs behind the ``toolkit`` command: fit an image, train a NeRF, render, evaluate, demo."""
