#!/usr/bin/env bash
# The package as users get it: `python -m build` makes the sdist and, from the sdist, the wheel (so a file that the
# sdist forgets fails here too); the wheel, not an editable install, goes into a fresh virtual environment, and
# from a folder outside the repository:
#   1. the import: sb3_bcq from that environment's site-packages, its version, py.typed and the shipped grids;
#   2. the README's Quick start, as written (.ci/readme_quickstart.py): a dataset made with the package's own
#      command, BCQ trained, saved, loaded and evaluated, on the core install alone;
#   3. the [zoo] extra added from the same wheel, then the zoo configs found from the installed package
#      (<prefix>/share/sb3_bcq/zoo_configs, setup.cfg's data_files) and a short `python -m sb3_bcq.train` on the
#      Quick start's dataset with no -conf, loaded back by `python -m sb3_bcq.enjoy`.
# torch comes from the Makefile's install-torch (the CPU build unless a GPU), as in .ci/smoke_extras.sh.
set -euo pipefail
cd "$(dirname "$0")/.."
root=$(pwd)
work=$(mktemp -d "${TMPDIR:-/tmp}/sb3_bcq-wheel.XXXXXX")
trap 'rm -rf "$work"' EXIT
export MPLBACKEND=Agg PYTHONWARNINGS=ignore::DeprecationWarning
step() { echo "--- [wheel, ${SECONDS} s] $*"; }

step "python -m build: sdist, then the wheel from the sdist"
python3 -m venv "$work/venv-build"
"$work/venv-build/bin/python" -m pip install -q build >"$work/build.log" 2>&1 || { tail -20 "$work/build.log"; exit 1; }
# (The sdist step writes sb3_bcq.egg-info/ into the checkout, which .gitignore ignores; the wheel is built apart.)
"$work/venv-build/bin/python" -m build --outdir "$work/dist" "$root" >>"$work/build.log" 2>&1 \
    || { tail -30 "$work/build.log"; exit 1; }
sdist=$(ls "$work"/dist/*.tar.gz)
wheel=$(ls "$work"/dist/*.whl)
python3 - "$sdist" "$wheel" <<'EOF'
import sys
import tarfile
import zipfile

sdist, wheel = sys.argv[1:]
in_wheel = zipfile.ZipFile(wheel).namelist()
for shipped in ("sb3_bcq/py.typed", "sb3_bcq/experiments/grids/hopper_small.yml", "share/sb3_bcq/zoo_configs/bcq.yml"):
    assert any(name.endswith(shipped) for name in in_wheel), f"the wheel lacks {shipped}"
in_sdist = tarfile.open(sdist).getnames()
for shipped in ("zoo_configs/bcq.yml", "README.md", "sb3_bcq/py.typed"):
    assert any(name.endswith(shipped) for name in in_sdist), f"the sdist lacks {shipped}"
print(f"{sdist.rsplit('/', 1)[-1]} ({len(in_sdist)} files), {wheel.rsplit('/', 1)[-1]} ({len(in_wheel)} files)")
EOF

step "the wheel alone in a fresh venv (core requirements)"
venv="$work/venv"
python3 -m venv "$venv"
py="$venv/bin/python"
make --no-print-directory -C "$root" install-torch PYTHON="$py" >"$work/install.log" 2>&1 \
    && "$py" -m pip install -q "$wheel" >>"$work/install.log" 2>&1 \
    || { tail -20 "$work/install.log"; exit 1; }
mkdir "$work/outside"
cd "$work/outside"

step "import from site-packages"
"$py" - "$root" <<'EOF'
import importlib.resources
import pathlib
import sys

import sb3_bcq
from sb3_bcq import BCQ  # noqa: F401  (the lazy export resolves)

root, installed = pathlib.Path(sys.argv[1]).resolve(), pathlib.Path(sb3_bcq.__file__).resolve()
assert root not in installed.parents, f"sb3_bcq imported from the checkout ({installed}), not the wheel"
assert "site-packages" in installed.parts, installed
package = importlib.resources.files("sb3_bcq")
assert package.joinpath("py.typed").is_file(), "py.typed not installed"
grids = sorted(path.name for path in package.joinpath("experiments", "grids").iterdir() if path.name.endswith(".yml"))
assert "hopper_small.yml" in grids, grids
print(f"sb3_bcq {sb3_bcq.__version__} from {installed.parent}; py.typed; {len(grids)} grids")
EOF

step "the README's Quick start, as written, on the core install"
python3 "$root/.ci/readme_quickstart.py" --python "$py" --readme "$root/README.md" --workdir "$work/quickstart"

step "the zoo extra from the wheel: configs found in the installed package, a short train and enjoy"
"$py" -m pip install -q "$wheel[zoo]" >>"$work/install.log" 2>&1 || { tail -20 "$work/install.log"; exit 1; }
"$py" - <<'EOF'
import pathlib
import sys

from sb3_bcq.zoo import ZOO_CONFIG_DIR

expected = pathlib.Path(sys.prefix) / "share" / "sb3_bcq" / "zoo_configs"
assert ZOO_CONFIG_DIR == expected, f"zoo configs looked up in {ZOO_CONFIG_DIR}, installed in {expected}"
names = sorted(path.stem for path in ZOO_CONFIG_DIR.glob("*.yml"))
assert {"bcq", "ddpg", "offline_ddpg", "bc", "vae_bc", "dqn_discretized", "discrete_bcq"} <= set(names), names
print(f"zoo configs in {ZOO_CONFIG_DIR}: {', '.join(names)}")
EOF
"$py" -m sb3_bcq.train --algo bcq --env Pendulum-v1 --dataset "$work/quickstart/data/pendulum-random" -n 200 \
    --eval-freq 100 --eval-episodes 2 --seed 0 -f "$work/logs" -params 'policy_kwargs:dict(net_arch=[32, 32])'
"$py" -m sb3_bcq.enjoy --algo bcq --env Pendulum-v1 -f "$work/logs" --no-render -n 200
echo "the wheel installs and runs from a fresh environment"
