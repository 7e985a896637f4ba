"""A browser viewer that relights the asset's own SVBRDF (``svbrdf view``).

``bundle.py`` reads the asset as a DCC would (:mod:`pipeline.render.asset`: the USD stage and the
textures its attributes name) and writes browser-friendly copies of exactly those values (raw
little-endian arrays: 16-bit cluster ids, float32 weights and basis parameters) with a
``scene.json``; ``static/`` holds the page (plain WebGL2, no library, no network) whose fragment
shader evaluates seed eq. 2 per pixel the way :mod:`pipeline.render.asset` does; ``server.py``
serves a bundle on localhost. Nothing here knows about the fitter.
"""
