#!/usr/bin/env bash
# The wheels of gpu_session.sh's bench-mj41 stage (issue #13: mujoco 4.1 against the 3.17 pin), for the lent
# GPU machine's Python 3.12 / x86-64, into ignored folders of the current checkout. Run from the project root.
#   .whl41/            mujoco, mujoco-core, mujoco-mjx 4.1.0, trimesh, pytest (+ iniconfig, pluggy): ~18 MB,
#                      carried beside .whl in the stage's call
#   .warp119_1..3/     warp-lang 1.19.0 (mujoco-mjx 4.1's warp) in three parts under the 64 MiB upload limit,
#                      each taken to the machine by a copy call: carry .warp119_N, run `cp .warp119_N/* /tmp/`
# With PY=3.11 (this machine's venv) it fetches the cp311 wheels into .whl41_cp311/ instead, for the CPU check:
#   pip install --no-deps --target DIR .whl41_cp311/{mujoco,warp}*.whl; PYTHONPATH=DIR:$PWD python -m pytest tests/test_warp.py
set -euo pipefail
PY=${PY:-3.12}
dest=.whl41; [ "$PY" = 3.12 ] || dest=.whl41_cp${PY/./}
for d in "$dest" .warp119_1 .warp119_2 .warp119_3; do
  grep -qx "/$d/" .git/info/exclude 2>/dev/null || echo "/$d/" >> .git/info/exclude
done
get() {  # pip download of binary wheels for the target Python into $1
  python3 -m pip download -q --no-deps --only-binary=:all: --python-version "$PY" --implementation cp \
    --platform manylinux_2_28_x86_64 --platform manylinux_2_27_x86_64 --platform manylinux_2_17_x86_64 \
    --platform manylinux2014_x86_64 --platform any -d "$@"
}
rm -rf "$dest"; mkdir -p "$dest"
get "$dest" mujoco==4.1.0 mujoco-core==4.1.0 mujoco-mjx==4.1.0 trimesh pytest iniconfig pluggy
tmp=$(mktemp -d)
get "$tmp" warp-lang==1.19.0
if [ "$PY" = 3.12 ]; then
  rm -rf .warp119_1 .warp119_2 .warp119_3; mkdir -p .warp119_1 .warp119_2 .warp119_3
  ( cd "$tmp" && split -b 50M warp_lang-*.whl warp119_part_ )
  mv "$tmp"/warp119_part_aa .warp119_1/; mv "$tmp"/warp119_part_ab .warp119_2/; mv "$tmp"/warp119_part_ac .warp119_3/
else
  mv "$tmp"/warp_lang-*.whl "$dest"/   # the CPU check installs it with the rest
fi
rm -rf "$tmp"; du -sh "$dest" .warp119_* 2>/dev/null || true
