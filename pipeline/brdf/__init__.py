"""Numeric core of the material fit (Lensch et al., EGWR 2001, sections 5 - 7).

Arrays in, arrays out: no file I/O, no USD. Modules

* :mod:`.lafortune`  - the Lafortune model (eq. 2), its Jacobian, parameter layout and bounds
* :mod:`.fitting`    - eq. 1 error, nlopt fits of single BRDFs, covariance, 6.1 selection
* :mod:`.clustering` - splitting / reclustering (6.2 - 6.4, eqs. 3 - 5)
* :mod:`.projection` - per-cluster bases, batched NNLS (eq. 7), PFA (eq. 8)
* :mod:`.materials`  - :func:`fit_materials`, the only entry point of the fit stage
* :mod:`.synthetic`  - lumitexels from known BRDFs for tests and benchmarks
"""
from .materials import MaterialFit, MaterialFitConfig, fit_materials

__all__ = ["MaterialFit", "MaterialFitConfig", "fit_materials"]
