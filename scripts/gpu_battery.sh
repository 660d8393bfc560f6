#!/usr/bin/env bash
# The standard GPU runs, one per device call (each call is limited to 10 minutes), once the Warp/Newton parts
# are unpacked (../shared/gpu/README.md; usd-core travels as a wheel in .whl/):
#   bash .gpu/p2/unpack.sh && python3 -m pip install -q --no-index --no-deps --target /tmp/site .whl/*.whl \
#     && bash scripts/gpu_battery.sh check
#   bash scripts/gpu_battery.sh recondition | bench | train [minutes [agents [name [train_policy.py options]]]]
#   bash scripts/gpu_battery.sh eval policy.pt name [eval_policy.py options]
#   (later calls, machine still warm). Named runs can train side by side on one card to compare options at
#   equal wall time, e.g. `train 6 4096 a & train 6 4096 b --env residual_scale=0.1; wait`.
#   eval scores a policy (a run's /tmp/gwrun-NAME/policy.pt, or the shipped one as a baseline on the same card)
#   on 36 healthy bodies, levels 0.75 and 1 and the full range in about a minute (21 min on a 2-core CPU), into
#   $OUT/eval-NAME; its figures compare only with others from the same kind of card.
# Results land under $OUT (or out/gpu). The first run on a fresh machine also compiles the kernels (~2 min).
# Training resumes across calls (in /tmp/gwrun while the machine stays warm) and across machines: the
# checkpoint comes back split into 15 MB parts (run/ckpt.part.*, as device results are at most 16 MB a
# file); copy them into runs/gait/ here. A named run brings back no parts: split them in its last call
# (`split -b 15m /tmp/gwrun-NAME/checkpoint.pt $OUT/run-NAME/ckpt.part.`) and copy them into runs/NAME/.
# On a fresh machine the train step resumes from them if a call carried them (see the step), else from
# the shipped policy's weights (assets/policy/policy.pt). The parts are git-ignored and may not outlast a
# session here: to continue a run in a later one, commit its policy.pt (under 5 MB) and pass `--init-from FILE`
# after the name (the later --init-from wins): its weights, iteration and anatomy level, fresh optimiser moments.
# One call carries at most 64 MiB with the checkout: p2 and .whl/ together are 53 MiB, so with a checkout over
# about 10 MB the wheel goes in a call of its own.
set -euo pipefail
out=${OUT:-out/gpu}
mkdir -p "$out"
export PYTHONPATH=$PWD:/tmp/site MUJOCO_GL=egl PYTHONUNBUFFERED=1
step=${1:?usage: gpu_battery.sh check|recondition|bench|train [minutes [agents [name [options]]]]|eval policy name [options]}
case "$step" in
  check) python3 scripts/check_devices.py --device cuda:0 --out "$out" ;;
  recondition) python3 scripts/profile_recondition.py --device cuda:0 --agents 8192 --count 4096 --reps 3 ;;
  bench) python3 scripts/bench_sim.py --device cuda:0 --agents 1024 4096 8192 16384 --reps 10 --peer --check --out "$out" ;;
  eval) python3 scripts/eval_policy.py --policy "${2:?eval needs a policy.pt}" --device cuda:0 --agents 4 --seconds 10 \
         --levels 0.75 1 --out "$out/eval-${3:?eval needs a name}" --no-progress "${@:4}" ;;
  train)
    # The run lives in /tmp/gwrun, which outlasts a call while the machine stays warm. A fresh machine
    # resumes from the checkpoint parts (and log.csv) in runs/gait/, or runs/NAME/ for a named run, if a call
    # carried them there (35-39 MB: a call of its own, carrying only the parts and the log), else starts from
    # the shipped policy's weights.
    # A named run (the argument after agents) has its own folders and Warp kernel cache (side-by-side runs would
    # otherwise compile into one cache at once), takes the further arguments as train_policy.py options
    # and brings back only policy.pt and log.csv.
    name=${4:-}
    run=/tmp/gwrun${name:+-$name}
    res="$out/run${name:+-$name}"
    extra=("${@:5}")
    if [ -n "$name" ]; then
      # Seeded from the cache this shell would use (WARP_CACHE_PATH if set, else Warp's default).
      seed_cache=${WARP_CACHE_PATH:-$HOME/.cache/warp}
      export WARP_CACHE_PATH=/tmp/warpcache-$name
      [ -d "$WARP_CACHE_PATH" ] || [ ! -d "$seed_cache" ] || cp -r "$seed_cache" "$WARP_CACHE_PATH"
    fi
    mkdir -p "$run" "$res"
    carried=runs/${name:-gait}
    if [ ! -f "$run/checkpoint.pt" ] && ls "$carried"/ckpt.part.* >/dev/null 2>&1; then
      cat "$carried"/ckpt.part.* > "$run/checkpoint.pt"
      cp "$carried/log.csv" "$run/" 2>/dev/null || true
    fi
    init=()
    [ -f assets/policy/policy.pt ] && init=(--init-from assets/policy/policy.pt)
    python3 scripts/train_policy.py --device cuda:0 --envs "${3:-4096}" --minutes "${2:-6}" --run "$run" \
      --no-progress ${init[@]+"${init[@]}"} ${extra[@]+"${extra[@]}"}
    cp "$run/policy.pt" "$run/log.csv" "$res/"
    # A named run's checkpoint stays on the machine (side-by-side runs would bring back too much at once).
    [ -z "$name" ] || exit 0
    split -b 15m "$run/checkpoint.pt" "$res/ckpt.part."
    # The compiled kernels, to carry to the next fresh machine (saves ~95 s of compilation there): copy
    # warp_cache.tar.xz to .gpu/ here, carry it with the first part, and unpack it in that call with
    # `mkdir -p ~/.cache && tar -xJf .gpu/warp_cache.tar.xz -C ~/.cache`. A checkout without one can make
    # one on the CPU, `python scripts/precompile_cuda.py` (4 min; the kernels the CPU run launches only).
    cache=$(python3 -c "import warp as wp; wp.config.quiet = True; wp.init(); print(wp.config.kernel_cache_dir)" 2>/dev/null | tail -1) || true
    [ -d "$cache" ] || { echo "no Warp kernel cache found: not kept"; exit 0; }
    # Stored as warp/<version>, where Warp looks by default, whichever cache folder the run used.
    tar -C "$(dirname "$(dirname "$cache")")" --transform "s,^[^/]*,warp," \
      -cf - "$(basename "$(dirname "$cache")")/$(basename "$cache")" \
      | xz -T0 -6 > "$out/warp_cache.tar.xz"
    [ "$(stat -c %s "$out/warp_cache.tar.xz")" -le 15728640 ] || { echo "kernel cache over 15 MB: not kept"; rm "$out/warp_cache.tar.xz"; } ;;
  *) echo "unknown step $step (check|recondition|bench|train|eval)"; exit 2 ;;
# Warp's module-load lines are counted, not printed: how much a carried kernel cache saved.
esac 2>&1 | awk '/^Module .* load on device/ { if (/\(compiled\)/) built++; else loaded++; next }
  { print; fflush() }
  END { if (built + loaded) printf "Warp modules: %d compiled, %d from the kernel cache\n", built, loaded }'
