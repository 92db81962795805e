# Sourced by the training scripts: a venv with PyPI torch 2.13.0 (the libtorch tch 0.26 pins)
# and the environment tch's build and its binaries need.
VENV="${P2M_TRAIN_VENV:-$PWD/.venv-train}"
if [ ! -x "$VENV/bin/python3" ] || ! "$VENV/bin/python3" -c 'import torch' 2>/dev/null; then
    python3 -m venv "$VENV" 2>/dev/null || {
        apt-get update -q && DEBIAN_FRONTEND=noninteractive apt-get install -y -q python3-venv
        python3 -m venv "$VENV"
    }
    "$VENV/bin/pip" install -q "torch==2.13.0"
fi
export PATH="$VENV/bin:$PATH"
export LIBTORCH_USE_PYTORCH=1
LD_LIBRARY_PATH="$("$VENV/bin/python3" -c 'import os, torch; print(os.path.join(os.path.dirname(torch.__file__), "lib"))'):${LD_LIBRARY_PATH:-}"
export LD_LIBRARY_PATH
