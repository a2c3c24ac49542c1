#!/usr/bin/env bash
# The GPU check: one short script for a machine with an NVIDIA GPU, nvcc-free, with PyTorch
# and the CUDA libraries but no Rust toolchain. It builds nothing there.
#
# Here (the build machine), once:
#   exports="$(scripts/cuda-toolchain.sh --link)" && eval "$exports"
#   cargo build --release -p gr1 --features cuda,nccl
#   scripts/gpu-check.sh --stage target/gpu-check     # the stripped binary, xz-compressed
# There (the GPU machine), from the repository root of the carried tree (tracked files, so
# tests/fixtures, travel with it; carry target/gpu-check):
#   scripts/gpu-check.sh target/gpu-check             # writes target/gpu-check/report.json
# The tree that travels is limited to 64 MiB, and the tracked files take 53 MB of it (43 MB
# of fixtures). The stripped CPU binary is 25 MB and would not fit; compressed with xz it is
# 6 MB. --stage prints the sizes, and the check unpacks the binary with Python's lzma.
#
# It runs, each step with its own time limit, and records every result (or why it failed)
# in one JSON report:
#   1. parity: the tiny official checkpoint on cuda:0 against the PyTorch outputs (1e-4), and
#      the same with bf16 autocast products (--bf16; its differences are recorded);
#   2. gr1 bench model and gr1 bench step on cuda:0, f32 and bf16;
#   3. gr1 bench train --device cuda:0 --batch 32, f32 and bf16, encoders in the loop and
#      from the feature cache (both in one run);
#   4. a 2-minute fine-tuning run of the demo configuration on cuda:0 (stopped by its time
#      limit, as planned), whose loss must fall, and a shorter one in bf16;
#   5. the tiny model as a 1-rank NCCL job (WORLD_SIZE=1, the nccl build);
#   6. scripts/bench_torch_train.py on the same GPU, f32 and bf16 autocast, for the ratio.
# Every step's peak GPU memory is sampled the same way (see step), for the memory goal.
# Typical time on one H100: well under the limits, which add up to about 13 minutes.
set -uo pipefail
cd "$(dirname "$0")/.."

if [[ "${1:-}" == "--stage" ]]; then
  dir="${2:?--stage DIR}"
  set -e
  mkdir -p "$dir/bin"
  rm -f "$dir/bin/gr1"
  cp target/release/gr1 "$dir/bin/gr1.full"
  strip "$dir/bin/gr1.full"
  xz -T0 -6 -c "$dir/bin/gr1.full" >"$dir/bin/gr1.xz"
  rm "$dir/bin/gr1.full"
  du -sh "$dir/bin/gr1.xz"
  git ls-files -z | xargs -0 du -cb | tail -n 1 | awk '{printf "tracked files: %.1f MB\n", $1 / 1e6}'
  echo "carry $dir (the limit is 64 MiB in all, tracked files included)"
  exit 0
fi

dir="${1:?usage: scripts/gpu-check.sh DIR (staged with --stage DIR)}"
gr1="$dir/bin/gr1"
fx=tests/fixtures/gr1-tiny
out="$dir/out"
mkdir -p "$out"
report="$dir/report.json"
python="${GR1_TORCH_PYTHON:-python3}"
if [[ ! -x "$gr1" ]]; then
  "$python" -c 'import lzma, shutil, sys; shutil.copyfileobj(lzma.open(sys.argv[1]), open(sys.argv[2], "wb"))' \
    "$gr1.xz" "$gr1" && chmod +x "$gr1"
fi
# The CUDA libraries gr1 links against come from the machine (its torch wheels carry them).
for lib in $("$python" - <<'EOF' 2>/dev/null
import glob, os, site
roots = site.getsitepackages()
print(" ".join(sorted({os.path.dirname(p) for r in roots for p in glob.glob(r + "/nvidia/**/lib/*.so*", recursive=True)})))
EOF
); do
  LD_LIBRARY_PATH="$lib${LD_LIBRARY_PATH:+:$LD_LIBRARY_PATH}"
done
export LD_LIBRARY_PATH

results=()
# step NAME SECONDS COMMAND...: runs it, keeps its output in out/NAME.log, records the result.
# The GPU's used memory is sampled every 100 ms while it runs (nvidia-smi, out/NAME.mem), the
# same way for gr1 and for PyTorch: `gpu_peak_mib` is the most the device held, CUDA context
# and allocator caches included, less what it held before the step.
step() {
  local name="$1" limit="$2"
  shift 2
  local t0=$SECONDS rc sampler
  nvidia-smi --query-gpu=memory.used --format=csv,noheader,nounits -i 0 -lms 100 >"$out/$name.mem" 2>/dev/null &
  sampler=$!
  timeout "$limit" "$@" >"$out/$name.log" 2>&1
  rc=$?
  kill "$sampler" 2>/dev/null
  wait "$sampler" 2>/dev/null
  local secs=$((SECONDS - t0))
  results+=("$("$python" - "$name" "$rc" "$secs" "$out/$name.log" "$out/$name.mem" "$idle_mib" <<'PY'
import json, sys
name, rc, secs, log, mem, idle = sys.argv[1:]
used = [int(l) for l in open(mem, errors="replace").read().split() if l.isdigit()]
peak = max(used) - int(idle) if used and idle.isdigit() else None
print(json.dumps({"step": name, "rc": int(rc), "seconds": round(float(secs), 1), "gpu_peak_mib": peak, "tail": open(log, errors="replace").read()[-3000:]}))
PY
)")
  echo "$name: rc $rc in $secs s"
}

nvidia-smi --query-gpu=name,memory.total,driver_version --format=csv >"$out/gpu.txt" 2>&1
idle_mib="$(nvidia-smi --query-gpu=memory.used --format=csv,noheader,nounits -i 0 2>/dev/null | head -n 1 | tr -d ' ')"
step convert 30 "$gr1" convert --weights "$fx/model.safetensors" --official-config "$fx/config.json" --out "$out/model"
step parity 60 bash -c "'$gr1' predict --device cuda:0 --model '$out/model' --inputs '$fx/inputs.safetensors' --out '$out/outputs.safetensors' --trace && '$gr1' compare '$out/outputs.safetensors' '$fx/outputs.safetensors' --atol 1e-4"
step parity_bf16 30 bash -c "'$gr1' predict --device cuda:0 --bf16 --model '$out/model' --inputs '$fx/inputs.safetensors' --out '$out/outputs-bf16.safetensors' && '$gr1' compare '$out/outputs-bf16.safetensors' '$fx/outputs.safetensors' --atol 0.05"
step bench_model 45 "$gr1" bench model --device cuda:0 --preset calvin --repeats 5
step bench_model_bf16 45 "$gr1" bench model --device cuda:0 --bf16 --preset calvin --repeats 5
step bench_step 45 "$gr1" bench step --device cuda:0 --preset calvin --repeats 20
step bench_step_bf16 45 "$gr1" bench step --device cuda:0 --bf16 --preset calvin --repeats 20
step bench_train 75 "$gr1" bench train --device cuda:0 --preset calvin --batch 32 --repeats 3
step bench_train_bf16 75 "$gr1" bench train --device cuda:0 --bf16 --preset calvin --batch 32 --repeats 3
# Stopped by its limit after 2 minutes (rc 124, as planned): the loss must have fallen.
step finetune 120 "$gr1" finetune --device cuda:0 --data tests/fixtures/calvin/training --config models/gr1-demo.json --train-image-encoder --train-text-encoder --max-steps 100000 --batch-size 32 --out "$out/ft"
step finetune_bf16 45 "$gr1" finetune --device cuda:0 --precision bf16 --data tests/fixtures/calvin/training --config models/gr1-demo.json --train-image-encoder --train-text-encoder --max-steps 100 --batch-size 32 --out "$out/ft-bf16"
step nccl_1_rank 60 env WORLD_SIZE=1 RANK=0 LOCAL_RANK=0 MASTER_ADDR=127.0.0.1 MASTER_PORT=29511 "$gr1" finetune --data tests/fixtures/calvin/training --config models/gr1-tiny.json --max-steps 20 --batch-size 8 --out "$out/ft-nccl"
step torch_f32 90 "$python" scripts/bench_torch_train.py --device cuda --batch 32 --repeats 5
step torch_bf16 90 "$python" scripts/bench_torch_train.py --device cuda --batch 32 --repeats 5 --autocast

"$python" - "$report" "$out" "${results[@]}" <<'EOF'
import json, sys, pathlib
report, out, *steps = sys.argv[1:]
steps = [json.loads(s) for s in steps]
def losses(run):
    p = pathlib.Path(out, run, "metrics.jsonl")
    if not p.exists():
        return None
    ls = [json.loads(l)["loss"]["total"] for l in p.read_text().splitlines() if l.strip()]
    return {"steps": len(ls), "first": ls[0], "last": ls[-1], "falls": ls[-1] < ls[0]} if ls else None
doc = {
    "gpu": pathlib.Path(out, "gpu.txt").read_text(),
    "steps": steps,
    "finetune_loss": losses("ft"),
    "finetune_bf16_loss": losses("ft-bf16"),
    "nccl_loss": losses("ft-nccl"),
}
# The memory goal: gr1's training bench against PyTorch's, as nvidia-smi saw them.
peak = {s["step"]: s.get("gpu_peak_mib") for s in steps}
doc["gpu_peak_mib"] = {
    precision: {"gr1": peak.get(g), "torch": peak.get(t), "gr1_at_most_torch": None if None in (peak.get(g), peak.get(t)) else peak[g] <= peak[t]}
    for precision, g, t in (("f32", "bench_train", "torch_f32"), ("bf16", "bench_train_bf16", "torch_bf16"))
}
# The 2-minute fine-tuning run ends at its time limit (124) by design.
planned = {"finetune": (0, 124)}
doc["ok"] = all(s["rc"] in planned.get(s["step"], (0,)) for s in steps) and all(
    bool(doc[k] and doc[k]["falls"]) for k in ("finetune_loss", "finetune_bf16_loss"))
pathlib.Path(report).write_text(json.dumps(doc, indent=2))
print(f"wrote {report}: ok={doc['ok']}")
EOF
