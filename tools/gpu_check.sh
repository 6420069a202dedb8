#!/usr/bin/env bash
# The GPU check (issue 14), made for the lent device machine: no network, no cargo. It runs a
# lastmeter binary built elsewhere and carried over (tools/gpu_check.sh --build, here, makes it),
# records everything under OUT and prints a summary; tools/gpu_report.py turns OUT into the
# README's table and checks the step decisions afterwards, on any machine.
#
#   tools/gpu_check.sh --build                 # here: the release binaries, stripped and gzipped
#                                              # into target/gpu/: lastmeter.gz (features gpu,vulkan:
#                                              # SPIR-V on Vulkan), lastmeter-wgsl.gz (features gpu:
#                                              # WGSL); 47 MB in all
#   tools/gpu_check.sh [--bin target/gpu/lastmeter] [--runs 10] [--budget 480] [--out DIR]
#                      [--devices "vulkan wgpu cuda"] [--cases "step dinov2 ..."] [--cpu]
#
# Device call (the device tool carries ignored paths; tests/fixtures are tracked and travel):
#   run(command="tools/gpu_check.sh --out $OUT", carry=["target/gpu"], timeout_s=540)
#
# Steps, each recorded as it finishes (a run cut off by --budget or the call's limit still
# brings back what it did):
#   1. env.txt       nvidia-smi, vulkaninfo --summary, Vulkan ICDs, libcuda/libnvrtc/libvulkan
#   2. devices.jsonl `lastmeter devices`: adapters, driver, the selected one, f16 support
#   3. parity.jsonl  every fixture of tests/fixtures/{dinov2,owlv2,sam2,decoder} through
#                    `lastmeter infer` on the first usable GPU device, f32 and f16, against
#                    PyTorch's outputs (`lastmeter compare`; f32 bars: 1e-3 DINOv2 and the
#                    decoder, 1e-2 OWLv2 and SAM2; f16: reported, bars as in tests/half.rs)
#   4. step/         the end-to-end fixture cases through `lastmeter step` (f32, f16), JSON and
#                    masks, for gpu_report.py to compare with PyTorch's decisions
#   5. bench.jsonl   `lastmeter bench` of every model at its real size and the warm step,
#                    N timed runs after 2 warm-ups (autotune), per usable GPU device and precision
#   6. with --cpu:   the same bench of the step on the device machine's CPU, for comparison
set -uo pipefail
cd "$(dirname "$0")/.."

if [[ "${1:-}" == "--build" ]]; then
    # flex (CPU, default) + wgpu with fusion and autotune + SPIR-V. Add CUDA with
    # GPU_FEATURES=gpu,vulkan,cuda where the build may download: cubecl-cuda's build downloads
    # LLVM (tracel-llvm-bundler), which the machines here cannot reach. cudarc's bindings are then
    # pinned to CUDA 12.4 (driver >= 550) instead of its default, the newest toolkit it knows.
    # Stripped they are ~100 MB each (cubecl's kernels, naga, fusion), over the device tool's
    # 64 MiB carry: target/gpu holds them gzipped (~26 MB each), gpu_check.sh unpacks them there.
    set -e
    mkdir -p target/gpu target/gpu-bin
    CUDARC_CUDA_VERSION="${CUDARC_CUDA_VERSION:-12040}" cargo build --release --features "${GPU_FEATURES:-gpu,vulkan}" --bin lastmeter
    strip -o target/gpu-bin/lastmeter target/release/lastmeter
    # The WGSL-only build beside it (features gpu), to time WGSL against SPIR-V on one adapter.
    if [[ "${GPU_WGSL:-1}" == 1 ]]; then
        cargo build --release --features gpu --bin lastmeter
        strip -o target/gpu-bin/lastmeter-wgsl target/release/lastmeter
    fi
    for b in target/gpu-bin/*; do gzip -9 -c "$b" >"target/gpu/$(basename "$b").gz"; done
    ls -l target/gpu-bin target/gpu
    du -sh target/gpu
    exit 0
fi

BIN=target/gpu-bin/lastmeter
RUNS=10
BUDGET=480
OUT_DIR="${OUT:-target/gpu_check}"
DEVICES="vulkan wgpu cuda"
CPU=0
CASES="step dinov2 owlv2 owlv2-text sam2-image sam2-decoder decoder"
while [[ $# -gt 0 ]]; do
    case "$1" in
        --bin) BIN="$2"; shift 2 ;;
        --runs) RUNS="$2"; shift 2 ;;
        --budget) BUDGET="$2"; shift 2 ;;
        --out) OUT_DIR="$2"; shift 2 ;;
        --devices) DEVICES="$2"; shift 2 ;;
        --cases) CASES="$2"; shift 2 ;;
        --cpu) CPU=1; shift ;;
        *) echo "gpu_check.sh: unknown argument $1" >&2; exit 2 ;;
    esac
done
mkdir -p "$OUT_DIR/parity" "$OUT_DIR/step" "$OUT_DIR/logs"
START=$(date +%s)
left() { echo $(( BUDGET - ($(date +%s) - START) )); }
say() { echo "[gpu_check $(( $(date +%s) - START ))s] $*" | tee -a "$OUT_DIR/log.txt" >&2; }
# Runs a command with at most the budget left (and at most $1 seconds); its stderr to a log.
bounded() {
    local cap="$1" log="$2"; shift 2
    local t; t=$(left); (( t > cap )) && t=$cap
    if (( t < 5 )); then say "skipped (budget): $*"; return 124; fi
    timeout -k 5 "$t" "$@" 2>"$OUT_DIR/logs/$log"
}

# The carried binaries come gzipped (target/gpu/*.gz): unpack them beside where --bin points.
if [[ ! -x "$BIN" ]]; then
    mkdir -p "$(dirname "$BIN")"
    for z in target/gpu/*.gz; do
        [[ -f "$z" ]] && gzip -dc "$z" >"$(dirname "$BIN")/$(basename "$z" .gz)" && chmod +x "$(dirname "$BIN")/$(basename "$z" .gz)"
    done
fi
if [[ ! -x "$BIN" ]]; then
    say "no binary at $BIN (build it here first: tools/gpu_check.sh --build, then carry target/gpu)"
    exit 1
fi

# 1. What the machine has.
{
    echo "## date"; date -u
    echo "## uname"; uname -a
    echo "## cpu"; nproc; grep -m1 'model name' /proc/cpuinfo
    echo "## memory"; free -g 2>/dev/null | head -2
    echo "## nvidia-smi"
    if command -v nvidia-smi >/dev/null; then
        nvidia-smi --query-gpu=name,driver_version,memory.total,compute_cap,clocks.max.sm --format=csv 2>&1
        nvidia-smi 2>&1 | head -15
    else
        echo "not found"
    fi
    echo "## vulkaninfo --summary"
    if command -v vulkaninfo >/dev/null; then vulkaninfo --summary 2>&1 | head -60; else echo "not found"; fi
    echo "## Vulkan ICDs"
    ls -l /usr/share/vulkan/icd.d /etc/vulkan/icd.d 2>&1
    echo "## libraries"
    ldconfig -p 2>/dev/null | grep -E 'libcuda\.so|libnvrtc|libvulkan|libnvidia-(glvkspirv|gpucomp)|libGLX_nvidia' || echo "none of libcuda, libnvrtc, libvulkan in ldconfig"
    echo "## NVIDIA_* / CUDA_* environment"
    env | grep -E '^(NVIDIA|CUDA)_' || echo "none"
    echo "## glibc (the binary is dynamic: it loads libvulkan at run time)"
    ldd --version 2>&1 | head -1
    echo "## binary"
    ls -l "$BIN"; "$BIN" --version
} >"$OUT_DIR/env.txt" 2>&1
say "env: $(grep -A1 '^## nvidia-smi' "$OUT_DIR/env.txt" | tail -1)"

# 2. The binary's own view of the devices.
bounded 120 devices.err "$BIN" devices >"$OUT_DIR/devices.jsonl"
cat "$OUT_DIR/devices.jsonl" >&2
USABLE=()
declare -A HAS_F16
for d in $DEVICES; do
    line=$(grep "\"device\":\"$d\"" "$OUT_DIR/devices.jsonl" || true)
    if [[ -n "$line" && "$line" == *'"selected"'* && "$line" != *'"error"'* ]]; then
        USABLE+=("$d")
        [[ "$line" == *'"f16":true'* ]] && HAS_F16[$d]=1
    fi
done
precisions() { if [[ -n "${HAS_F16[$1]:-}" ]]; then echo "f32 f16"; else echo "f32"; fi; }
if (( ${#USABLE[@]} == 0 )); then
    say "no usable GPU device among: $DEVICES (see devices.jsonl and env.txt)"
else
    say "usable GPU devices: ${USABLE[*]} (f16 on: ${!HAS_F16[*]})"
fi

# 3. Model parity on the first usable device, against PyTorch's outputs.
PRIMARY="${USABLE[0]:-}"
tol_of() { case "$1" in dinov2|decoder) echo 1e-3 ;; *) echo 1e-2 ;; esac; }
if [[ -n "$PRIMARY" ]]; then
    for prec in $(precisions "$PRIMARY"); do
        for model in dinov2 owlv2 sam2 decoder; do
            for case in tests/fixtures/$model/*/; do
                [[ -f "$case/inputs.safetensors" && -d "$case/checkpoint" ]] || continue
                name="$PRIMARY-$prec-$model-$(basename "$case")"
                out="$OUT_DIR/parity/$name.safetensors"
                t0=$(date +%s%N)
                if bounded 120 "$name.err" "$BIN" infer "$model" --checkpoint "$case/checkpoint" --inputs "$case/inputs.safetensors" \
                    --output "$out" --device "$PRIMARY" --precision "$prec" >/dev/null; then
                    ms=$(( ($(date +%s%N) - t0) / 1000000 ))
                    tol=$(tol_of "$model"); [[ "$prec" == f16 ]] && tol=""
                    res=$("$BIN" compare "$out" "$case/expected.safetensors" ${tol:+--tol $tol} 2>>"$OUT_DIR/logs/$name.err")
                    echo "{\"device\":\"$PRIMARY\",\"precision\":\"$prec\",\"model\":\"$model\",\"case\":\"$(basename "$case")\",\"process_ms\":$ms,\"result\":${res:-null}}" >>"$OUT_DIR/parity.jsonl"
                    rm -f "$out"
                else
                    echo "{\"device\":\"$PRIMARY\",\"precision\":\"$prec\",\"model\":\"$model\",\"case\":\"$(basename "$case")\",\"failed\":\"$(tail -c 300 "$OUT_DIR/logs/$name.err" | tr -d '"\\\n')\"}" >>"$OUT_DIR/parity.jsonl"
                fi
            done
        done
        say "parity $PRIMARY $prec: $(grep -c "\"precision\":\"$prec\"" "$OUT_DIR/parity.jsonl") fixtures, $(grep "\"precision\":\"$prec\"" "$OUT_DIR/parity.jsonl" | grep -c '"pass":false\|"failed"') failed"
    done
fi

# 4. The end-to-end cases (PyTorch's decisions in tests/fixtures/e2e/cases.json). `nodetect`
#    patches the OWLv2 weights in memory in tests/e2e.rs, so it is left to the test suite.
E2E=tests/fixtures/e2e
if [[ -n "$PRIMARY" ]]; then
    step_case() { # name current-views prompt [extra step arguments]
        local name="$1" current="$2" prompt="$3"; shift 3
        local dir="$OUT_DIR/step/$PRIMARY-$prec-$name"; mkdir -p "$dir"
        bounded 180 "step-$PRIMARY-$prec-$name.err" "$BIN" step --weights "$E2E/weights" --goal "$E2E/views/goal" \
            --current "$E2E/$current" --prompt "$prompt" "$@" --device "$PRIMARY" --precision "$prec" \
            --debug-dir "$dir" >"$dir/step.json" || say "step $name $prec failed: $(tail -c 300 "$OUT_DIR/logs/step-$PRIMARY-$prec-$name.err")"
        rm -f "$dir/goal.png" "$dir/current.png"
    }
    for prec in $(precisions "$PRIMARY"); do
        step_case same views/goal cat
        step_case moved views/moved cat
        step_case resized views/rescaled " a cat. "
        step_case previous views/moved cat --choose previous --previous-box 971,83,1669,434
        say "e2e $PRIMARY $prec: $(ls "$OUT_DIR"/step/"$PRIMARY-$prec"-*/step.json 2>/dev/null | wc -l) cases"
    done
fi

# 5. Speed: every model at its real size and the warm step, one process per build, device and
#    precision. In the `vulkan` build a Vulkan adapter runs SPIR-V under `--device wgpu` too, so
#    `wgpu` is timed there only when `vulkan` is not usable; WGSL is timed with the `gpu`-only
#    build beside it (target/gpu/lastmeter-wgsl), where one was carried.
bench() { # build-label binary device
    local build="$1" bin="$2" d="$3"
    for prec in $(precisions "$d"); do
        bounded 400 "bench-$build-$d-$prec.err" "$bin" bench $CASES --runs "$RUNS" --warmup 2 --device "$d" --precision "$prec" \
            | sed "s/^{/{\"build\":\"$build\",/" >>"$OUT_DIR/bench.jsonl" \
            || say "bench $build $d $prec stopped: $(tail -c 300 "$OUT_DIR/logs/bench-$build-$d-$prec.err")"
        say "bench $build $d $prec: $(grep "\"build\":\"$build\"" "$OUT_DIR/bench.jsonl" | grep "\"device\":\"$d\"" | grep -c "\"precision\":\"$prec\"") cases"
    done
}
for d in "${USABLE[@]}"; do
    [[ "$d" == wgpu && " ${USABLE[*]} " == *" vulkan "* ]] && continue
    bench "$(basename "$BIN")" "$BIN" "$d"
done
WGSL_BIN="$(dirname "$BIN")/lastmeter-wgsl"
if [[ -x "$WGSL_BIN" && " ${USABLE[*]} " == *" wgpu "* ]]; then
    bench lastmeter-wgsl "$WGSL_BIN" wgpu
fi

# 6. The same machine's CPU.
if (( CPU )); then
    bounded 300 bench-cpu.err "$BIN" bench step --runs 3 --warmup 1 --device cpu >>"$OUT_DIR/bench.jsonl" || say "cpu bench stopped"
fi

say "done; summary:"
if command -v python3 >/dev/null; then python3 tools/gpu_report.py "$OUT_DIR" || true; else cat "$OUT_DIR/bench.jsonl"; fi
