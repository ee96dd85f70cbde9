#!/bin/sh
# Installs torch into the virtual environment of interpreter $1 (called by `make install`).
# TORCH_SPEC: the requirement (default torch==2.13.0). TORCH_INDEX: the index to take it
# from; unset: PyTorch's CPU wheel index on Linux without nvidia-smi (no CUDA build pulled
# in), the default index elsewhere. The CPU index is probed with a short timeout first and,
# where it is unreachable or the install from it fails, the default index serves.
set -eu
PY=$1
SPEC=${TORCH_SPEC:-torch==2.13.0}
CPU_INDEX=https://download.pytorch.org/whl/cpu
PROBE_S=${TORCH_PROBE_TIMEOUT:-5}

if "$PY" -W ignore -c "import torch" 2>/dev/null; then
    echo "torch: $("$PY" -W ignore -c 'import torch; print(torch.__version__)') already installed"
    exit 0
fi
INDEX=${TORCH_INDEX:-}
if [ -z "$INDEX" ] && [ "$(uname -s)" = Linux ] && ! command -v nvidia-smi >/dev/null 2>&1; then
    INDEX=$CPU_INDEX
fi
if [ -z "$INDEX" ]; then
    echo "torch: installing $SPEC from the default index"
    exec "$PY" -m pip install -q "$SPEC"
fi
# reachable within PROBE_S seconds, name lookup included (any HTTP answer counts), else
# fall back at once
if "$PY" - "$INDEX/" "$PROBE_S" <<'PYEOF' 2>/dev/null
import sys, threading, urllib.error, urllib.request
answered = []
def probe():
    try:
        urllib.request.urlopen(sys.argv[1], timeout=float(sys.argv[2])).close()
    except urllib.error.HTTPError:
        pass
    answered.append(True)
worker = threading.Thread(target=probe, daemon=True)
worker.start()
worker.join(float(sys.argv[2]))
sys.exit(0 if answered else 1)
PYEOF
then
    echo "torch: installing $SPEC from $INDEX"
    if "$PY" -m pip install -q --timeout 15 --retries 1 --index-url "$INDEX" "$SPEC"; then
        exit 0
    fi
    echo "note: installing $SPEC from $INDEX failed; using the default index instead"
else
    echo "note: $INDEX is unreachable (${PROBE_S} s probe); installing $SPEC from the default index instead"
fi
exec "$PY" -m pip install -q "$SPEC"
