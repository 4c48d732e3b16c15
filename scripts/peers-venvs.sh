# Sourced by the scripts that run the peers (Stable-Baselines3, Sample Factory) or read rl-zoo's
# PPO entries, so their pins live in one place:
#   sb3_venv DIR [PACKAGE ...]  sets $venv to a Python venv with SB3 2.9.2, torch 2.16.0, numpy
#                               2.4.6, Gymnasium 1.4.0 with MuJoCo 3.17.0 and PyYAML 6.0.5 (the
#                               versions the fixtures and RESULTS.md were made with) and the
#                               packages named: $SB3_VENV when set (made there if it is not yet,
#                               reused if it is), else DIR/sb3 (DIR a temp dir the caller deletes).
#   sf_venv DIR                 sets $venv to one with Sample Factory 2.1.1, on torch 2.5.1 (SF
#                               needs torch.jit.script, which torch 2.16 no longer has), numpy
#                               1.26.4, Gymnasium 0.29.1 (SF requires < 1.0, so its tasks are v4)
#                               and MuJoCo 3.17.0: $SF_VENV when set, else DIR/sf, as above.
#   zoo_ppo_yml DIR             writes DIR/ppo.yml, rl-baselines3-zoo 2.9.2's PPO file, from its
#                               wheel pinned by hash (tests/zoo/requirements.txt), never installed.
peers_venv() { # DIR PACKAGE...: $venv at DIR, made with the packages unless it is there
  venv=$1
  shift
  if [ ! -x "$venv/bin/python" ]; then
    python3 -m venv "$venv"
    "$venv/bin/pip" install --quiet "$@"
  fi
}

sb3_venv() {
  local dir=$1
  shift
  peers_venv "${SB3_VENV:-"$dir/sb3"}" "stable-baselines3==2.9.2" "torch==2.16.0" "numpy==2.4.6" \
    "gymnasium[mujoco]==1.4.0" "mujoco==3.17.0" "PyYAML==6.0.5" "$@"
}

sf_venv() {
  peers_venv "${SF_VENV:-"$1/sf"}" "sample-factory==2.1.1" "torch==2.5.1" "numpy==1.26.4" \
    "gymnasium[mujoco]==0.29.1" "mujoco==3.17.0"
}

zoo_ppo_yml() {
  local dir=$1 root
  root=$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)
  python3 -m pip download --quiet --no-deps --require-hashes -r "$root/tests/zoo/requirements.txt" -d "$dir"
  python3 -c 'import sys, zipfile, glob; z = zipfile.ZipFile(glob.glob(sys.argv[1] + "/rl_zoo3-2.9.2-*.whl")[0]); open(sys.argv[1] + "/ppo.yml", "wb").write(z.read("rl_zoo3/hyperparams/ppo.yml"))' "$dir"
}
