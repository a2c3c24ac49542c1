#!/usr/bin/env bash
# Installs Intel MKL from PyPI (mkl-static, mkl-devel, mkl-include, intel-openmp) into
# target/mkl-venv and prints the environment for building gr1 with the `mkl` feature:
#
#   eval "$(scripts/setup-mkl.sh)"
#   cargo build --release -p gr1 --features mkl
#
# About 1.9 GB on disk. MKL is Intel's (Intel Simplified Software License); it is linked
# statically, except Intel OpenMP (libiomp5.so), which the binary finds through an rpath.
set -euo pipefail
cd "$(dirname "$0")/.."
venv=target/mkl-venv
if [ ! -f "$venv/include/mkl.h" ]; then
  python3 -m venv "$venv" >&2
  "$venv/bin/pip" install --quiet mkl-static mkl-devel mkl-include intel-openmp >&2
fi
echo "export MKLROOT=$PWD/$venv"
