#!/usr/bin/env bash
# ASan + UBSan run of the C++ ops: builds det6d_rt._ext with DET6D_SANITIZE=ON into build/sanitize,
# stages it next to a link tree of the Python sources, and runs the op tests (and the op fuzz
# families) against it with libasan preloaded. Any memory error or undefined behaviour aborts the
# test process, so the run fails.
#
#   tools/sanitize.sh                 # the op tests (default set below)
#   tools/sanitize.sh tests/test_nms.py -k iou   # any pytest arguments instead
#
# Needs g++ or clang++ with the sanitizer runtimes, cmake, ninja (or make), pybind11 and cmeel-eigen
# importable by $PYTHON (the project's build requirements). The regular install is not touched: the
# sanitized module lives only under build/sanitize and is imported only by this script's runs.
set -euo pipefail

cd "$(dirname "$0")/.."
ROOT=$(pwd)
PY=${PYTHON:-python}
BUILD=build/sanitize
STAGE=$BUILD/stage

generator=()
if command -v ninja >/dev/null 2>&1; then generator=(-G Ninja); fi
cmake -S . -B "$BUILD" "${generator[@]}" -DCMAKE_BUILD_TYPE=RelWithDebInfo -DDET6D_SANITIZE=ON \
  -DPython_EXECUTABLE="$(command -v "$PY")" >/dev/null
cmake --build "$BUILD" --target _ext

# Stage: det6d_rt = links to every source entry + the sanitized _ext; det6d_export = the sources.
rm -rf "$STAGE"
mkdir -p "$STAGE/det6d_rt"
for entry in "$ROOT"/python/det6d_rt/*; do
  case "$(basename "$entry")" in
    _ext.*.so | _ext.*.pyd | __pycache__) ;;
    *) ln -s "$entry" "$STAGE/det6d_rt/" ;;
  esac
done
cp "$BUILD"/_ext*.so "$STAGE/det6d_rt/"
ln -s "$ROOT/export/det6d_export" "$STAGE/det6d_export"
# An editable install puts a finder at the front of sys.meta_path that maps det6d_rt to the
# installed _ext; this sitecustomize (first on PYTHONPATH, so child processes load it too) removes
# it, so that every process of the run imports the staged package.
cat >"$STAGE/sitecustomize.py" <<'EOF'
import sys

sys.meta_path[:] = [
    f for f in sys.meta_path
    if not any(k.startswith("det6d") for k in getattr(f, "known_source_files", {}) or {})
]
EOF

CXX_BIN=$(grep -E '^CMAKE_CXX_COMPILER:' "$BUILD/CMakeCache.txt" | cut -d= -f2)
LIBASAN=$("$CXX_BIN" -print-file-name=libasan.so)
[ -f "$LIBASAN" ] || { echo "sanitize.sh: libasan not found for $CXX_BIN" >&2; exit 2; }
# libstdc++ preloaded too: python is not linked against it, and ASan's __cxa_throw interceptor
# must find the real one when it starts, or the first C++ exception aborts.
LIBSTDCXX=$("$CXX_BIN" -print-file-name=libstdc++.so)
PRELOAD="$LIBASAN"
[ -f "$LIBSTDCXX" ] && PRELOAD="$LIBASAN:$LIBSTDCXX"

if [ $# -eq 0 ]; then
  set -- tests/test_sampling.py tests/test_ball_query.py tests/test_grouping.py tests/test_nms.py \
    tests/test_box_iou.py tests/test_box_coder.py tests/test_bindings.py tests/test_runtime_mlp.py \
    "tests/test_fuzz.py::test_fuzz_ops"
fi

export PYTHONPATH="$ROOT/$STAGE${PYTHONPATH:+:$PYTHONPATH}"
# Python itself is not instrumented and keeps memory until exit: no leak report. Everything else
# (heap / stack overflows, use after free, UB) aborts with a report.
# Reports go to files (pytest captures stderr, and a report is printed as the process aborts).
LOGS=$ROOT/$BUILD/logs
rm -rf "$LOGS" && mkdir -p "$LOGS"
export ASAN_OPTIONS=detect_leaks=0:abort_on_error=1:detect_odr_violation=0:log_path=$LOGS/asan
export UBSAN_OPTIONS=print_stacktrace=1:halt_on_error=1:log_path=$LOGS/ubsan
# The sanitized module must be the one imported (checked before any test runs).
LD_PRELOAD="$PRELOAD" "$PY" -c "
import det6d_rt._ext as e
assert e.__file__.startswith('$ROOT/$STAGE/'), e.__file__
print('sanitized module:', e.__file__)
"
status=0
LD_PRELOAD="$PRELOAD" "$PY" -m pytest -q -p no:cacheprovider "$@" || status=$?
if compgen -G "$LOGS/*" >/dev/null; then
  echo "sanitize.sh: sanitizer reports:" >&2
  cat "$LOGS"/* >&2
  [ "$status" -ne 0 ] || status=1
fi
exit "$status"
