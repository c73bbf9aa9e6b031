#!/usr/bin/env bash
# Build (or refresh) the Python 3.12 venv that the LeRobot plugin and its tests run in.
# Idempotent: a second run with the venv already complete only re-checks it.
#   bash plugins/lerobot/setup_venv.sh            # venv at <repo>/.venv-lerobot
#   STP_LEROBOT_VENV=/some/where bash plugins/lerobot/setup_venv.sh
# LeRobot >= 0.5 needs Python >= 3.12; lerobot pins torch < 2.12, so pip fetches a CUDA build
# of torch from the package index (about 3 GB of nvidia-* wheels).
set -euo pipefail

LEROBOT_VERSION="${LEROBOT_VERSION:-0.6.1}"
here="$(cd "$(dirname "${BASH_SOURCE[0]}")" && pwd)"
repo="$(cd "$here/../.." && pwd)"
venv="${STP_LEROBOT_VENV:-$repo/.venv-lerobot}"

find_python312() {
  local cand
  for cand in "${PYTHON312:-}" python3.12; do
    [ -n "$cand" ] || continue
    if "$cand" -c 'import sys; assert sys.version_info[:2] == (3, 12)' 2>/dev/null; then
      command -v "$cand"; return 0
    fi
  done
  if command -v pyenv >/dev/null 2>&1; then
    local v
    for v in $(pyenv versions --bare 2>/dev/null | grep -E '^3\.12(\.|$)' | sort -V -r); do
      cand="$(pyenv root)/versions/$v/bin/python3.12"
      if [ -x "$cand" ]; then echo "$cand"; return 0; fi
    done
  fi
  echo "setup_venv.sh: no Python 3.12 found (set PYTHON312=/path/to/python3.12)" >&2
  return 1
}

stamp="$venv/.stp-lerobot-ready"
# dataset: LeRobotDataset; training: lerobot-train (accelerate, wandb); diffusion: diffusers;
# pusht: gym-pusht for lerobot-eval (renders headless through pygame).
want="lerobot[dataset,training,diffusion,pusht]==$LEROBOT_VERSION"
if [ -f "$stamp" ] && [ "$(cat "$stamp")" = "$want" ] && "$venv/bin/python" -c 'import lerobot, stp_hub, lerobot_policy_stp' 2>/dev/null; then
  echo "setup_venv.sh: $venv is ready ($want); checking it"
else
  if [ ! -x "$venv/bin/python" ]; then
    py="$(find_python312)"
    echo "setup_venv.sh: creating $venv with $py"
    "$py" -m venv "$venv"
  fi
  "$venv/bin/python" -m pip install --quiet --upgrade pip
  # One resolve for all three, so pip cannot pick a torch that one of them rejects.
  "$venv/bin/python" -m pip install --progress-bar off "$want" -e "$repo" -e "$here"
  echo "$want" > "$stamp.tmp" && mv "$stamp.tmp" "$stamp"
fi
"$venv/bin/python" -m pip check
"$venv/bin/python" -c 'import lerobot, stp_hub, lerobot_policy_stp; print("lerobot", lerobot.__version__, "| stp_hub", stp_hub.__version__, "| plugin ok")'
