#!/usr/bin/env bash
# Renders Meta-World expert episodes on this machine's CPU (scripts/metaworld_episodes.py),
# installing what that needs once: Mesa's EGL software renderer from Debian, and metaworld +
# mujoco (+ gymnasium, which imports `packaging` without declaring it) in .venv/metaworld.
#   bash scripts/metaworld.sh --out DIR [--tasks reach push] [--episodes N] [--size PX] [--jobs N] …
set -euo pipefail
cd "$(dirname "$0")/.."

need_apt=()
for pkg in libegl1 libgl1 libgl1-mesa-dri libopengl0; do
    dpkg -s "$pkg" >/dev/null 2>&1 || need_apt+=("$pkg")
done
if [ ${#need_apt[@]} -gt 0 ]; then
    echo "metaworld: apt-get install ${need_apt[*]}"
    apt-get update -qq
    DEBIAN_FRONTEND=noninteractive apt-get install -y -qq --no-install-recommends "${need_apt[@]}" >/dev/null
fi

venv=.venv/metaworld
if ! "$venv/bin/python" -c "import metaworld, mujoco, packaging" 2>/dev/null; then
    echo "metaworld: pip install metaworld==3.1.1 mujoco==3.3.0 into $venv"
    python3 -m venv "$venv"
    "$venv/bin/pip" install -q --disable-pip-version-check metaworld==3.1.1 mujoco==3.3.0 gymnasium packaging
fi

# One core for the software renderer: two renders in parallel beat one on two threads.
MUJOCO_GL=egl LP_NUM_THREADS=1 exec "$venv/bin/python" scripts/metaworld_episodes.py "$@"
