"""The paper's experiments, run from a checkout (they are not installed with pcx): `python -m experiments.<name>`
from the repository root, e.g. `python -m experiments.detection --help`. Each module is a thin command over the
package (`pcx.experiment`, `pcx.detect.agents`, `pcx.ppo.benign`, ...); experiments/README.md lists them."""
