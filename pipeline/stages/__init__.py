"""One module per pipeline stage, in pipeline order (see :data:`pipeline.runner.STAGE_ORDER`).

Each has ``NAME``, ``VERSION``, a frozen ``Config`` dataclass (a docstring per field) and
``run(ctx, config) -> figures``; see :mod:`pipeline.runner` for the contract.
"""
