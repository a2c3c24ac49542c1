#!/usr/bin/env bash
# Converts the tiny official fixture, runs it through gr1 and compares every output and
# intermediate with the official PyTorch results (tolerance 1e-4). Offline, about a minute
# including the build.
set -euo pipefail
cd "$(dirname "$0")/.."
fixture=tests/fixtures/gr1-tiny
out=target/gr1-tiny
cargo build --release -p gr1 --quiet
gr1=target/release/gr1
"$gr1" convert --weights "$fixture/model.safetensors" --official-config "$fixture/config.json" --out "$out"
"$gr1" predict --model "$out" --inputs "$fixture/inputs.safetensors" --out "$out/outputs.safetensors" --trace
"$gr1" compare "$out/outputs.safetensors" "$fixture/outputs.safetensors" --atol 1e-4
