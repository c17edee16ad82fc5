#!/usr/bin/env bash
# Each extra the README names, installed alone into a throwaway virtual environment, running the README's commands
# for it on tiny inputs: a requirement missing from an extra fails here with the missing module's name, which the
# test environment (every extra at once) cannot show.
#   [zoo]   python -m sb3_bcq.train on a 1k-step Pendulum dataset, python -m sb3_bcq.enjoy, rl_zoo3's all_plots
#   [ray]   a two-task tiny grid on --backend ray (its training task is a zoo run: [ray] includes [zoo])
#   [plots] python -m sb3_bcq.experiments plot and table on that finished grid
#   [export] python -m sb3_bcq.export on a tiny BCQ (checked with onnxruntime), and FQE of it with --true-value
#   [minari] export-minari, then BCQ on minari:<id>;  [hdf5] load_d4rl
#   [box2d], [atari] python -m sb3_bcq.datasets discrete on LunarLander-v3 and Pong
# The core install (torch and setup.cfg's install_requires, what every extra needs) is made once, in a fresh venv
# of its own; each extra's venv sees it through a .pth file, after its own site-packages, and pip installs only
# what the extra adds (measured: 33 s per extra instead of 99 s). pip never writes outside the venv it runs in, so
# the core venv stays the core install: checked at the end.
set -euo pipefail
cd "$(dirname "$0")/.."
root=$(pwd)
work=$(mktemp -d "${TMPDIR:-/tmp}/sb3_bcq-extras.XXXXXX")
trap 'rm -rf "$work"' EXIT
export MPLBACKEND=Agg OMP_NUM_THREADS=1 MKL_NUM_THREADS=1 PYTHONWARNINGS=ignore::DeprecationWarning
tiny_net='policy_kwargs:dict(net_arch=[32, 32])'

site_packages() { "$1" -c 'import sysconfig; print(sysconfig.get_paths()["purelib"])'; }

# The core venv: torch (the CPU build unless a GPU) and the package without extras.
core="$work/venv-core"
python3 -m venv "$core"
make --no-print-directory -C "$root" install-torch PYTHON="$core/bin/python" >"$work/core-install.log" 2>&1 \
    && "$core/bin/python" -m pip install -q -e "$root" >>"$work/core-install.log" 2>&1 \
    || { tail -20 "$work/core-install.log"; exit 1; }
core_site=$(site_packages "$core/bin/python")
core_freeze=$("$core/bin/python" -m pip freeze)

fresh_venv() {  # fresh_venv EXTRA: a new venv over the core one, with only that extra's requirements added
    local venv="$work/venv-$1"
    python3 -m venv "$venv"
    echo "$core_site" >"$(site_packages "$venv/bin/python")/_sb3_bcq_core.pth"
    "$venv/bin/python" -m pip install -q -e "$root[$1]" >"$work/$1-install.log" 2>&1 \
        || { tail -20 "$work/$1-install.log"; return 1; }
    echo "$venv/bin/python"
}

step() { echo "--- [$1] ${*:2}"; }

# [zoo]
py=$(fresh_venv zoo)
cd "$work"
step zoo "dataset, train, enjoy, all_plots"
"$py" -m sb3_bcq.datasets random --env Pendulum-v1 --size 1000 --seed 0 --out "$work/pendulum-random"
"$py" -m sb3_bcq.train --algo bcq --env Pendulum-v1 --dataset "$work/pendulum-random" -n 300 --eval-freq 100 \
    --eval-episodes 2 --seed 0 -f "$work/logs" -params "$tiny_net"
"$py" -m sb3_bcq.enjoy --algo bcq --env Pendulum-v1 -f "$work/logs" --no-render -n 200
"$py" -m rl_zoo3.plots.all_plots -a bcq -e Pendulum-v1 -f "$work/logs" --no-million --no-display

# [ray]
py=$(fresh_venv ray)
step ray "a two-task tiny grid on --backend ray"
cat >"$work/grid.yml" <<'EOF'
name: smoke-ray
scale: tiny
envs: [Pendulum-v1]
settings: [random]
algorithms: [bcq]
EOF
"$py" -m sb3_bcq.experiments grid "$work/grid.yml" --out "$work/grid" --backend ray --workers 2
"$py" -m sb3_bcq.experiments status "$work/grid"

# [plots]
py=$(fresh_venv plots)
step plots "plot and table of the finished grid"
"$py" -m sb3_bcq.experiments plot "$work/grid" --figure figure5 --env Pendulum-v1 --output "$work/figures"
"$py" -m sb3_bcq.experiments table "$work/grid" --figure figure5 --env Pendulum-v1 --output "$work/figure5.md"
test -s "$work/figures/figure5.png" && test -s "$work/figures/figure5.pdf" && test -s "$work/figure5.md"

# [export]
py=$(fresh_venv export)
step export "a tiny BCQ to ONNX, run with onnxruntime; FQE of it with the true value"
"$py" -c "from sb3_bcq import BCQ
m = BCQ('MlpPolicy', None, '$work/pendulum-random', policy_kwargs={'net_arch': [32, 32]}, seed=0)
m.learn(50)
m.save('$work/bcq.zip')"
"$py" -m sb3_bcq.export "$work/bcq.zip" --onnx "$work/bcq.onnx"
"$py" -m sb3_bcq.evaluate fqe --model "$work/bcq.zip" --dataset "$work/pendulum-random" --steps 200 \
    --net-arch 32,32 --true-value --samples 5 --mc-steps 20
test -s "$work/bcq.onnx"

# [minari]
py=$(fresh_venv minari)
step minari "export-minari of the Pendulum dataset, then BCQ on minari:<id>"
export MINARI_DATASETS_PATH="$work/minari"
"$py" -m sb3_bcq.datasets export-minari "$work/pendulum-random" --id smoke/pendulum-random-v0 --ref-episodes 2
"$py" -c "from sb3_bcq import BCQ
BCQ('MlpPolicy', None, 'minari:smoke/pendulum-random-v0', policy_kwargs={'net_arch': [32, 32]}, seed=0).learn(20)"

# [hdf5]
py=$(fresh_venv hdf5)
step hdf5 "load_d4rl of a D4RL-layout file"
"$py" -c "import h5py, numpy as np
from sb3_bcq.datasets import load_d4rl
n = 50
rng = np.random.default_rng(0)
with h5py.File('$work/tiny.hdf5', 'w') as f:
    f['observations'] = rng.normal(size=(n, 3)).astype(np.float32)
    f['actions'] = rng.uniform(-2, 2, size=(n, 1)).astype(np.float32)
    f['rewards'] = rng.normal(size=n).astype(np.float32)
    f['terminals'] = np.zeros(n, dtype=bool)
    f['timeouts'] = np.arange(n) % 25 == 24
assert load_d4rl('$work/tiny.hdf5', env_id='Pendulum-v1').buffer.size() > 0"

# [tensorboard]
py=$(fresh_venv tensorboard)
step tensorboard "BCQ with tensorboard_log= on a dataset folder, its event file read back"
"$py" -c "import glob
from tensorboard.backend.event_processing.event_accumulator import EventAccumulator
from sb3_bcq import BCQ
BCQ('MlpPolicy', None, '$work/pendulum-random', tensorboard_log='$work/tb', policy_kwargs={'net_arch': [32, 32]}).learn(20)
(events,) = glob.glob('$work/tb/**/events.out.tfevents.*', recursive=True)
accumulator = EventAccumulator(events)
accumulator.Reload()
assert 'train/critic_loss' in accumulator.Tags()['scalars'], accumulator.Tags()"

# [box2d]
py=$(fresh_venv box2d)
step box2d "a discrete dataset of LunarLander-v3 from SB3's DQN"
"$py" -m sb3_bcq.datasets discrete --env LunarLander-v3 --steps 300 --size 200 --n-eval-episodes 1 --out "$work/lunar"

# [atari]
py=$(fresh_venv atari)
step atari "a discrete dataset of an Atari game from SB3's DQN (AtariWrapper, 4 frames)"
"$py" -m sb3_bcq.datasets discrete --env PongNoFrameskip-v4 --steps 100 --size 50 --n-eval-episodes 0 --out "$work/pong"
cd "$root"
test "$("$core/bin/python" -m pip freeze)" = "$core_freeze" || { echo "an extra's install changed the core venv"; exit 1; }
echo "every extra works from a fresh environment"
