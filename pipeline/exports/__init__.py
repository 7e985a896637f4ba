"""Exports of the asset for downstream renderers (``svbrdf export``, ``docs/exports.md``)."""
