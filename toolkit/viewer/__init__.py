"""Looking at a scene in the browser: ``toolkit view`` (a live viser viewer) and a static HTML share.

Optional at import: ``import toolkit`` never imports this package, and only
:mod:`toolkit.viewer.server` needs viser (``pip install 'toolkit[viewer]'``).
"""
