#!/usr/bin/env bash
# The GPU path checked in one call (issue 16), offline, in at most 8 minutes on one GPU:
#   1. the device (nvidia-smi, torch.cuda.get_device_name)
#   2. python -m core bench --config paper --device cuda (fps end to end with writing,
#      GFLOP/s, utilisation against a matmul peak measured in the same run)
#   3. synthetic footage (python -m core synth) -> prepare -> 300 steps of each training
#      stage (motion, vq, gpt) at the paper preset; the first and last loss of each
#   4. train-speaker paused by SIGTERM in the middle of a stage, then the same command
#      resumed to the end
#   5. inference of the shipped sample model on the device
# Every part runs under its own time limit; the summary says which passed.  Nothing is
# downloaded.  A dry run of the script itself on a CPU:
#   GPU_CHECK_STEPS=3 GPU_CHECK_DEVICE=cpu GPU_CHECK_CONFIG=tiny tools/gpu_check.sh
# Settings (environment): GPU_CHECK_STEPS (300), GPU_CHECK_DEVICE (cuda), GPU_CHECK_CONFIG
# (paper), GPU_CHECK_OUT (a fresh temp folder), PY (.venv-core/bin/python when it exists,
# else python3).
set -u
cd "$(dirname "$0")/.."
ROOT=$(pwd)
STEPS=${GPU_CHECK_STEPS:-300}
DEV=${GPU_CHECK_DEVICE:-cuda}
CFG=${GPU_CHECK_CONFIG:-paper}
OUT=${GPU_CHECK_OUT:-$(mktemp -d /tmp/angie-gpu-check.XXXXXX)}
if [ -z "${PY:-}" ]; then
  if [ -x .venv-core/bin/python ]; then PY=.venv-core/bin/python; else PY=python3; fi
fi
export PYTHONPATH="$ROOT${PYTHONPATH:+:$PYTHONPATH}"
export SOURCE_DATE_EPOCH=${SOURCE_DATE_EPOCH:-1700000000}
SIZE=$("$PY" -c "from core.config import load_config; print(load_config('$CFG').image_size)")
T0=$(date +%s)
declare -A RESULT
mkdir -p "$OUT"
echo "gpu_check: device $DEV, config $CFG ($SIZE px), $STEPS steps per stage, work in $OUT"

section() { echo; echo "=== $1 ($(( $(date +%s) - T0 )) s)"; }
record() { RESULT[$1]=$2; echo "--- $1: $2"; }
loss_of() {  # the first and last "step i/N loss X" of a stage's log
  local log=$1 st=$2
  local first last
  first=$(grep -E "^train $st: step [0-9]+/" "$log" | head -1 | sed -E 's/.*loss ([^ ]+).*/\1/')
  last=$(grep -E "^train $st: step [0-9]+/" "$log" | tail -1 | sed -E 's/.*step ([0-9]+\/[0-9]+) loss ([^ ]+).*/\2 (step \1)/')
  echo "train $st: first loss $first, last loss $last"
}

section "1. device"
if command -v nvidia-smi >/dev/null 2>&1; then
  nvidia-smi --query-gpu=name,memory.total,driver_version,compute_cap --format=csv,noheader || nvidia-smi
else
  echo "nvidia-smi: not found"
fi
"$PY" - <<EOF
import torch
print("torch", torch.__version__, "cuda", torch.version.cuda, "available", torch.cuda.is_available())
if torch.cuda.is_available():
    print("device:", torch.cuda.get_device_name(0), "bf16:", torch.cuda.is_bf16_supported())
EOF
if [ "$DEV" = cuda ] && ! "$PY" -c "import torch,sys; sys.exit(0 if torch.cuda.is_available() else 1)"; then
  record device "FAIL (torch sees no CUDA GPU)"
else
  record device ok
fi

section "2. bench --config $CFG --device $DEV"
# --rss-fps 5: the memory part renders its 10 s and 120 s jobs at 5 fps (the speed is measured above it)
if timeout 150 "$PY" -m core bench --config "$CFG" --device "$DEV" --rss-fps 5 --json "$OUT/bench.json" \
    2>"$OUT/bench.log"; then
  grep -E "^bench: (real frame loop|end to end|utilisation|peak)" "$OUT/bench.log"; record bench ok
else
  rc=$?; tail -5 "$OUT/bench.log"; record bench "FAIL (exit $rc)"
fi

section "3. synth -> prepare -> $STEPS steps per stage at $CFG"
ok=1
timeout 60 "$PY" -m core synth --out "$OUT/synth" --speakers 1 --minutes 0.5 --size "$SIZE" \
    --clip-seconds 10 --seed 0 2>"$OUT/synth.log" || { tail -3 "$OUT/synth.log"; ok=0; }
[ $ok = 1 ] && { timeout 90 "$PY" -m core prepare --src "$OUT/synth" --out "$OUT/data" --config "$CFG" \
    --test-fraction 0 2>"$OUT/prepare.log" || { tail -3 "$OUT/prepare.log"; ok=0; }; }
tail -1 "$OUT/prepare.log" 2>/dev/null
if [ $ok = 1 ]; then
  timeout 240 "$PY" -m core train --all --no-fgd --config "$CFG" --data "$OUT/data" --out "$OUT/run" \
      --device "$DEV" --steps-motion "$STEPS" --steps-vq "$STEPS" --steps-gpt "$STEPS" \
      --batch-motion 8 --batch-vq 32 --batch-gpt 32 --refine-batch 8 --ckpt-every 100 \
      --log-every 5 2>"$OUT/train.log"
  rc=$?
  grep -E "^train (motion|vq|gpt): (steps|done|wrote)" "$OUT/train.log"
  for st in motion vq gpt; do loss_of "$OUT/train.log" $st; done
  if [ $rc = 0 ]; then record train ok; else tail -5 "$OUT/train.log"; record train "FAIL (exit $rc)"; fi
else
  record train "FAIL (no data)"
fi

section "4. train-speaker: SIGTERM in a stage, then the same command resumes"
KSTEPS=$(( STEPS / 3 > 2 ? STEPS / 3 : 3 ))
SPK=(--src "$OUT/synth" --run "$OUT/speaker" --model-out "$OUT/speaker.safetensors" --name "gpu check"
     --config "$CFG" --device "$DEV" --steps-motion "$KSTEPS" --steps-vq "$KSTEPS" --steps-gpt "$KSTEPS"
     --batch-motion 8 --batch-vq 32 --batch-gpt 8 --progress json)
if [ -d "$OUT/synth" ]; then
  "$PY" -m core train-speaker "${SPK[@]}" >"$OUT/speaker1.jsonl" 2>"$OUT/speaker1.log" &
  pid=$!
  half=$(( KSTEPS / 2 > 1 ? KSTEPS / 2 : 1 ))
  for _ in $(seq 1 1800); do       # up to 180 s until the vq stage is half way
    done_vq=$(grep -oE '"stage": "train vq", "done": [0-9]+' "$OUT/speaker1.jsonl" 2>/dev/null | tail -1 | grep -oE '[0-9]+$')
    [ -n "$done_vq" ] && [ "$done_vq" -ge "$half" ] && break
    kill -0 $pid 2>/dev/null || break
    sleep 0.1
  done
  kill -TERM $pid 2>/dev/null
  wait $pid; rc1=$?
  grep -E "paused" "$OUT/speaker1.log" | tail -1
  timeout 180 "$PY" -m core train-speaker "${SPK[@]}" >"$OUT/speaker2.jsonl" 2>"$OUT/speaker2.log"
  rc2=$?
  grep -E "resuming from|already trained|prepared from the same" "$OUT/speaker2.log"
  tail -1 "$OUT/speaker2.jsonl"
  if [ $rc1 = 130 ] && [ $rc2 = 0 ] && grep -q "resuming from" "$OUT/speaker2.log"; then
    record pause-resume ok
  else
    tail -3 "$OUT/speaker1.log" "$OUT/speaker2.log"; record pause-resume "FAIL (exit $rc1 then $rc2)"
  fi
else
  record pause-resume "FAIL (no synthetic footage)"
fi

section "5. the sample model's inference on $DEV"
if timeout 90 "$PY" -m core infer --audio samples/speech.wav --image samples/speaker.png \
    --model samples/models/angie-tiny.safetensors --out "$OUT/infer" --device "$DEV" 2>"$OUT/infer.log"; then
  tail -1 "$OUT/infer.log"; record infer ok
else
  rc=$?; tail -3 "$OUT/infer.log"; record infer "FAIL (exit $rc)"
fi

section "summary"
fail=0
for k in device bench train pause-resume infer; do
  echo "$k: ${RESULT[$k]:-not run}"
  case "${RESULT[$k]:-}" in ok) ;; *) fail=1 ;; esac
done
echo "total $(( $(date +%s) - T0 )) s; logs in $OUT"
exit $fail
