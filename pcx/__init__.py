"""pcx: PolicyCleanse in JAX/MJX.

Importing pcx pins the process to one CPU core where jaxlib < 0.11 would otherwise deadlock on a CPU-only
machine (`pcx._runtime`; PCX_CPU_PIN=0 opts out). Import pcx before running anything with JAX.
"""

from pcx import _runtime as _runtime

_runtime.pin_cpu_if_needed()
