"""Rendering of a Lafortune SVBRDF asset, read from USD + textures as a DCC would.

``asset.py`` turns the schema contract (``LafortuneSVBRDFAPI``) into arrays and a BRDF callable;
``renderer.py`` is an Embree ray caster whose core takes any "BRDF at hit points" callable, so
procedural materials (``pipeline.synth``) and assets render through the same code. Nothing here
knows about the fitter: if the renderer needs a number, the asset carries it.
"""
