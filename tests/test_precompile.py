"""``svbrdf precompile`` compiles every kernel signature the fit stage then uses.

A signature precompile misses is compiled during the user's first fit (the demo's cold start,
issue 19): the recovered session-24 change that gathers a cluster's samples as read-only copies
added one (lafortune's evaluation on read-only float32 arrays) without anyone noticing.
"""
from __future__ import annotations

import json
import subprocess
import sys

# In a fresh interpreter: the signatures every numba dispatcher of the package holds after
# precompile, then those the fit stage added. (In this process earlier tests compiled others.)
CHECK = r"""
import json, sys
from pathlib import Path
import numba
from pipeline.precompile import precompile
from pipeline.brdf.materials import MaterialFitConfig
from pipeline.runner import ObjectFolder, run_stage

def signatures():
    found = {}
    for module in list(sys.modules.values()):
        name = getattr(module, "__name__", "") or ""
        if name.startswith("pipeline"):
            for key, value in vars(module).items():
                if isinstance(value, numba.core.registry.CPUDispatcher):
                    found[f"{name}.{key}"] = {str(s) for s in value.signatures}
    return found

precompile()
before = signatures()
run_stage(ObjectFolder(Path(sys.argv[1])), "fit", MaterialFitConfig(), force=True)
after = signatures()
print(json.dumps({k: sorted(v - before.get(k, set())) for k, v in after.items() if v - before.get(k, set())}))
"""


def test_the_fit_stage_compiles_nothing_precompile_did_not(tmp_path, synthetic_capture, prepared_object):
    folder = prepared_object(synthetic_capture, tmp_path, density=0.3)
    done = subprocess.run([sys.executable, "-c", CHECK, str(folder.path)], capture_output=True, text=True, check=True)
    added = json.loads(done.stdout.strip().splitlines()[-1])
    assert added == {}, added
