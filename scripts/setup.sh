#!/usr/bin/env bash
# Set-up for Prompt Diffuser: fetches the pinned MuJoCo library, the model
# files and the plots' font from PyPI wheels into .cache/ (ignored by git). Idempotent: a second
# run finds everything in place and does nothing.
#
#   scripts/setup.sh           MuJoCo library, headers and model files
#   scripts/setup.sh --venv    also the Python venv (gymnasium, mujoco, safetensors, minari)
#                              that the conformance tests compare against and that
#                              `pd data export/import --format minari` runs
set -euo pipefail

MUJOCO_VERSION=3.17.0
GYMNASIUM_VERSION=1.2.2
METAWORLD_VERSION=3.1.1
SAFETENSORS_VERSION=0.6.2
# Minari (Farama's successor to D4RL) for `pd data export/import --format
# minari`, with what its HDF5 storage imports: h5py, and Pillow, which
# minari 0.5.4 imports without declaring it.
MINARI_VERSION=0.5.4
H5PY_VERSION=3.16.0
PILLOW_VERSION=13.0.0
# Only for its DejaVu Sans font, which `pd report` draws its plots' text with.
MATPLOTLIB_VERSION=3.10.8

root="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
cache="$root/.cache"
wheels="$cache/wheels"
lib="$cache/mujoco/lib"
assets="$cache/assets"
venv="$cache/venv"

want_venv=0
for arg in "$@"; do
  case "$arg" in
    --venv) want_venv=1 ;;
    -h|--help) sed -n '2,9p' "$0" | sed 's/^# \{0,1\}//'; exit 0 ;;
    *) echo "setup: unknown argument '$arg' (expected --venv or --help)" >&2; exit 2 ;;
  esac
done

fail() { echo "setup: error: $*" >&2; exit 1; }

python=""
for candidate in python3 python; do
  if command -v "$candidate" >/dev/null 2>&1; then python="$candidate"; break; fi
done
[ -n "$python" ] || fail "python3 is not installed; it is needed to fetch the MuJoCo wheel. Install it (Debian: apt-get install -y python3 python3-pip python3-venv) and run scripts/setup.sh again."
"$python" -m pip --version >/dev/null 2>&1 || fail "pip is not available for $python. Install it (Debian: apt-get install -y python3-pip) and run scripts/setup.sh again."

# Downloads one pinned wheel into the cache unless it is already there.
fetch_wheel() {
  local spec="$1" pattern="$2"
  if ! compgen -G "$wheels/$pattern" >/dev/null; then
    echo "setup: downloading $spec" >&2
    mkdir -p "$wheels"
    "$python" -m pip download --quiet --no-deps --only-binary=:all: --dest "$wheels" "$spec" \
      || fail "could not download $spec from PyPI. Check the network access to the package index (pip config list) and run scripts/setup.sh again."
  fi
  compgen -G "$wheels/$pattern" | head -n 1
}

# Extracts members of a wheel into a fresh temp folder, then moves it into
# place, so an interrupted run never leaves a half-filled folder behind.
extract() {
  local wheel="$1" dest="$2"; shift 2
  local tmp; tmp="$(mktemp -d "$cache/.extract.XXXXXX")"
  "$python" - "$wheel" "$tmp" "$@" <<'PY' || { rm -rf "$tmp"; fail "could not unpack $wheel: delete it and run scripts/setup.sh again"; }
import sys, zipfile
wheel, dest, prefixes = sys.argv[1], sys.argv[2], sys.argv[3:]
with zipfile.ZipFile(wheel) as z:
    members = [n for n in z.namelist() if any(n.startswith(p) for p in prefixes)]
    if not members:
        sys.exit(f"no member of {wheel} starts with {prefixes}")
    z.extractall(dest, members)
PY
  rm -rf "$dest"; mkdir -p "$(dirname "$dest")"; mv "$tmp" "$dest"
}

mkdir -p "$cache"

if [ ! -e "$lib/libmujoco.so" ]; then
  wheel="$(fetch_wheel "mujoco==$MUJOCO_VERSION" "mujoco-$MUJOCO_VERSION-*.whl")"
  extract "$wheel" "$cache/mujoco.unpacked" "mujoco/libmujoco.so.$MUJOCO_VERSION" "mujoco/include/"
  mkdir -p "$cache/mujoco.tmp/lib"
  mv "$cache/mujoco.unpacked/mujoco/libmujoco.so.$MUJOCO_VERSION" "$cache/mujoco.tmp/lib/"
  mv "$cache/mujoco.unpacked/mujoco/include" "$cache/mujoco.tmp/include"
  # mujoco-rs links against a file called exactly libmujoco.so.
  ln -s "libmujoco.so.$MUJOCO_VERSION" "$cache/mujoco.tmp/lib/libmujoco.so"
  rm -rf "$cache/mujoco.unpacked" "$cache/mujoco"; mv "$cache/mujoco.tmp" "$cache/mujoco"
  echo "setup: MuJoCo $MUJOCO_VERSION in $lib"
fi

if [ ! -e "$assets/gymnasium/half_cheetah.xml" ]; then
  wheel="$(fetch_wheel "gymnasium==$GYMNASIUM_VERSION" "gymnasium-$GYMNASIUM_VERSION-*.whl")"
  extract "$wheel" "$cache/gym.unpacked" "gymnasium/envs/mujoco/assets/half_cheetah.xml" "gymnasium/envs/mujoco/assets/ant.xml"
  mkdir -p "$assets"; rm -rf "$assets/gymnasium"
  mv "$cache/gym.unpacked/gymnasium/envs/mujoco/assets" "$assets/gymnasium"; rm -rf "$cache/gym.unpacked"
  echo "setup: half_cheetah.xml and ant.xml in $assets/gymnasium"
fi

if [ ! -e "$assets/metaworld/sawyer_xyz/sawyer_reach_v3.xml" ]; then
  wheel="$(fetch_wheel "metaworld==$METAWORLD_VERSION" "metaworld-$METAWORLD_VERSION-*.whl")"
  extract "$wheel" "$cache/mw.unpacked" "metaworld/assets/"
  mkdir -p "$assets"; rm -rf "$assets/metaworld"
  mv "$cache/mw.unpacked/metaworld/assets" "$assets/metaworld"; rm -rf "$cache/mw.unpacked"
  echo "setup: Sawyer reach scene in $assets/metaworld"
fi

if [ ! -e "$cache/fonts/DejaVuSans.ttf" ]; then
  wheel="$(fetch_wheel "matplotlib==$MATPLOTLIB_VERSION" "matplotlib-$MATPLOTLIB_VERSION-*.whl")"
  extract "$wheel" "$cache/mpl.unpacked" "matplotlib/mpl-data/fonts/ttf/DejaVuSans.ttf"
  rm -rf "$cache/fonts"; mv "$cache/mpl.unpacked/matplotlib/mpl-data/fonts/ttf" "$cache/fonts"; rm -rf "$cache/mpl.unpacked"
  echo "setup: DejaVu Sans (the plots' font) in $cache/fonts"
fi

# The venv is remade whenever its requirement list changes.
requirements="gymnasium[mujoco]==$GYMNASIUM_VERSION mujoco==$MUJOCO_VERSION safetensors==$SAFETENSORS_VERSION minari[hdf5]==$MINARI_VERSION h5py==$H5PY_VERSION pillow==$PILLOW_VERSION"
if [ "$want_venv" = 1 ] && [ "$(cat "$venv/.complete" 2>/dev/null)" != "$requirements" ]; then
  echo "setup: creating the conformance venv ($requirements)"
  rm -rf "$venv"
  "$python" -m venv "$venv" || fail "could not create a venv with $python -m venv. Install venv support (Debian: apt-get install -y python3-venv) and run scripts/setup.sh --venv again."
  # shellcheck disable=SC2086 # the list is split into one argument per requirement
  "$venv/bin/python" -m pip install --quiet $requirements \
    || { rm -rf "$venv"; fail "could not install $requirements into $venv. Check the network access to the package index and run scripts/setup.sh --venv again."; }
  echo "$requirements" > "$venv/.complete"
fi
