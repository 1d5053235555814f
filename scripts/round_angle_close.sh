#!/usr/bin/env bash
# One whole round of the default model on the fixed close camera `angle_close`, as rounds 20 and
# 23 ran it (docs/model_experiments.md): record the episodes and the held-out sets, convert them,
# fine-tune the autoencoder with the object term and then its decoder alone, train the teacher
# from the shipped weights, distil the 4-step student, evaluate it and run the plan-choice benches.
#
#   scripts/round_angle_close.sh WORK              # WORK: a folder for data, runs and results
#
# Every stage skips what WORK already holds and every training stage resumes from its newest
# checkpoint, so after an interruption the same command goes on where it stopped. The sizes are
# the recipe's by default; a smaller run (a check of the script, or a device with little time)
# changes them through the environment:
#
#   DEVICE          cpu | cuda (training stages; the evaluation runs on the CPU)   default cpu
#   JOBS            recorders run at once                                          default 2
#   EPISODES        seeds per task and variant of each perturbed-plan command      default 20
#   PAIR_EPISODES   seeds of each every-kind command                               default 3
#   HELDOUT         held-out seeds per task and variant                            default 5
#   SETS            held-out candidate sets per command (six commands)             default 3
#   VAE_STEPS, VAE_DECODER_STEPS, TEACHER_STEPS, TEACHER_DECAY, DISTILL_STEPS
#                                                          default 500, 600, 15000, 2000, 40
#   EVAL_CLIPS      held-out clips of the frame figures                            default 12
#   GRIPPER_TOKENS  1: the teacher starts with gripper tokens (round 15) and trains
#                   the command's pathways at 30x the rate                         default 0
#   MIX_CAMERA      a second camera (round 26: angle): the training episodes are
#                   recorded again through it, and the teacher and the student
#                   train on batches of both views (`train-subset --mix`); their
#                   runs and evaluation get the suffix _mix, and the model is also
#                   evaluated on the held-out episodes and sets of MIX_HELDOUT,
#                   MIX_SETS (a dataset and a folder of sets of that camera)       default none
#   DX, PY          the dreamx-phi executable, the Python of the benches           default .venv's
#
# Prints the stage it runs and ends with the evaluation's results.md. Run end to end on a 2-core
# CPU at toy sizes (EPISODES=1 PAIR_EPISODES=1 HELDOUT=1 SETS=1, 4 steps per stage: 7 min, and
# 29 s to run again with everything in place), also with MIX_CAMERA=angle (its evaluations
# then run on the given held-out data of that camera); at the recipe's sizes the teacher alone is
# some 4.5 h there (1.1 s per step), and the latent cache of a mixed run (4520 clips) 20 min.
set -euo pipefail

if [[ $# -ne 1 ]]; then
    sed -n '2,/^set -e/{/^set -e/d;p}' "$0" | sed 's/^# \{0,1\}//'
    exit 2
fi
WORK=$1
REPO=$(cd "$(dirname "$0")/.." && pwd)
DX=${DX:-"$REPO/.venv/bin/dreamx-phi"}
PY=${PY:-"$REPO/.venv/bin/python"}
DEVICE=${DEVICE:-cpu}
JOBS=${JOBS:-2}
EPISODES=${EPISODES:-20}
PAIR_EPISODES=${PAIR_EPISODES:-3}
HELDOUT=${HELDOUT:-5}
SETS=${SETS:-3}
VAE_STEPS=${VAE_STEPS:-500}
VAE_DECODER_STEPS=${VAE_DECODER_STEPS:-600}
TEACHER_STEPS=${TEACHER_STEPS:-15000}
TEACHER_DECAY=${TEACHER_DECAY:-2000}
DISTILL_STEPS=${DISTILL_STEPS:-40}
EVAL_CLIPS=${EVAL_CLIPS:-12}
GRIPPER_TOKENS=${GRIPPER_TOKENS:-0}
MIX_CAMERA=${MIX_CAMERA:-}
MIX_HELDOUT=${MIX_HELDOUT:-}
MIX_SETS=${MIX_SETS:-}
export MUJOCO_GL=${MUJOCO_GL:-egl}

if [[ ! -x $DX ]]; then
    echo "error: $DX not found; run \`make install\` in $REPO first" >&2
    exit 2
fi
mkdir -p "$WORK/bags" "$WORK/runs"
cd "$WORK"
stage() { echo "== $(date -u +%H:%M:%S) $*"; }

# 1. Episodes: round 18's mix (switched plans, scripted-start ones, pairs that share a start).
W7="grasp_offset=6 high_meet=2 wrong_arm=1 early_close=1 late_close=1 stop_short=1 no_receive=1 waypoint_noise=1"
WP="scripted=1 early_close=1 late_close=1 no_receive=1 grasp_offset=1 high_meet=1"
stage "recording episodes and held-out candidate sets ($JOBS at once)"
D="\"$DX\" dataset --cameras angle_close --no-progress"  # resumes: recorded seeds are kept
train_episodes=(  # the training episodes' commands, after D and before the camera's folder
    "--out bags/sw8 --first-seed 10400 --episodes $EPISODES --switch-time 1.0 2.5 --weights $W7"
    "--out bags/sw8b --first-seed 10420 --episodes $EPISODES --switch-time 1.0 2.5 --weights $W7"
    "--out bags/gen_a --first-seed 10030 --episodes $EPISODES"
    "--out bags/gen_b --first-seed 10050 --episodes $EPISODES"
    "--out bags/pairs_a --first-seed 10800 --episodes $PAIR_EPISODES --every-kind --weights $WP"
    "--out bags/pairs_b --first-seed 10803 --episodes $PAIR_EPISODES --every-kind --weights $WP"
)
commands=("$D --out bags/heldout --held-out --episodes $HELDOUT")
for t in "${train_episodes[@]}"; do
    commands+=("$D $t")
done
if [[ -n $MIX_CAMERA ]]; then  # the same training episodes through the second camera
    M="\"$DX\" dataset --cameras $MIX_CAMERA --no-progress"
    for t in "${train_episodes[@]}"; do
        commands+=("$M ${t/--out bags\//--out bags_$MIX_CAMERA/}")
    done
fi
for variant_seed in clean:90100 clean:90103 randomised:90100; do  # the six held-out commands
    variant=${variant_seed%:*} seed=${variant_seed#*:}
    for task_start in transfer_cube:1.4 insertion:2.0; do
        task=${task_start%:*} start=${task_start#*:}
        out=cands_heldout/${task}_${variant}_$seed
        # a set that exists is not written again: a command that did not finish starts over
        commands+=("[ \$(ls -d $out/*_candidates 2>/dev/null | wc -l) -ge $SETS ] || { rm -rf $out && \"$DX\" sim candidates --task $task --variant $variant --seed $seed --sets $SETS --cameras angle_close --height 96 --width 128 --start-time $start --out $out; }")
    done
done
printf '%s\n' "${commands[@]}" | xargs -d "\n" -P "$JOBS" -I{} sh -c "{} > /dev/null"

# 2. LeRobot datasets at 10 fps (the dataset command resumes; conversions are skipped when done).
cat > topics.yaml <<'EOF'
fps: 10
cameras:
  angle_close:
    image: {topics: [/observation/angle_close/image/compressed, /observation/angle_close/image], policy: nearest}
    depth: {topics: [/observation/angle_close/depth/compressed, /observation/angle_close/depth], required: false}
    mask: {topics: [/observation/angle_close/mask], required: false}
plan_period_s: 0.1
EOF
if [[ ! -f ds_heldout/meta/info.json ]]; then
    stage "converting the held-out episodes"
    "$DX" convert bags/heldout/*/ --out ds_heldout --config topics.yaml --workers "$JOBS"
fi
# The training episodes' bag folders under $1 (bags, or bags_$MIX_CAMERA), read off
# train_episodes so that a command added there is converted too.
train_bags() {
    local t out
    for t in "${train_episodes[@]}"; do
        out=${t#--out bags/}
        printf '%s ' "$1/${out%% *}/*/"
    done
}
if [[ ! -f ds_train/meta/info.json ]]; then
    stage "converting the training episodes"
    # shellcheck disable=SC2046  # the globs are meant to expand
    "$DX" convert $(train_bags bags) --out ds_train --config topics.yaml --workers "$JOBS"
fi

if [[ -n $MIX_CAMERA && ! -f ds_train_$MIX_CAMERA/meta/info.json ]]; then
    stage "converting the training episodes of $MIX_CAMERA"
    sed "s/angle_close/$MIX_CAMERA/g" topics.yaml > "topics_$MIX_CAMERA.yaml"
    # shellcheck disable=SC2046
    "$DX" convert $(train_bags "bags_$MIX_CAMERA") --out "ds_train_$MIX_CAMERA" \
        --config "topics_$MIX_CAMERA.yaml" --workers "$JOBS"
fi

# 3. Training stages: skipped when their model folder exists, resumed when they were stopped.
mix=() sfx=""
if [[ -n $MIX_CAMERA ]]; then
    mix=(--mix "ds_train_$MIX_CAMERA" "$MIX_CAMERA") sfx=_mix
fi
train() {  # train NAME ARGS...: dreamx-phi train-subset into runs/NAME
    local name=$1
    shift
    local out=runs/$name resume=()
    if [[ -f $out/model/config.json ]]; then
        return 0
    fi
    if [[ -f $out/run.json || -e $out/cache ]]; then
        resume=(--resume)
    fi
    stage "training $name ${resume[*]}"
    "$DX" train-subset "$@" --dataset ds_train --config sim-small --cameras angle_close \
        --out "$out" "${resume[@]}" --eval-every 0 --device "$DEVICE"
}
plans=(--plan-poses action --plan-gripper action)
train vae vae --clip-every 8 --init "$REPO/dreamx_phi_ros/default_model" --steps "$VAE_STEPS" \
    --decay-steps $((VAE_STEPS * 3 / 10)) --batch-size 2 --vae-object-weight 1 --seed 1 \
    --checkpoint-every 50 --warmup-steps 10 --lr 2e-4 --ema-decay 0.99
train vae_d vae --clip-every 8 --init runs/vae/model --vae-decoder-only --steps "$VAE_DECODER_STEPS" \
    --decay-steps $((VAE_DECODER_STEPS / 4)) --batch-size 2 --vae-object-weight 1 --seed 2 \
    --checkpoint-every 50 --warmup-steps 10 --lr 2e-4 --ema-decay 0.99
[[ -f runs/init/config.json ]] || "$DX" model with-vae "$REPO/dreamx_phi_ros/default_model" runs/init \
    --vae runs/vae/model
init=runs/init pathway=()
if [[ $GRIPPER_TOKENS == 1 ]]; then  # zero-initialised: the copy predicts as runs/init does
    init=runs/init_tok pathway=(--gripper-lr-scale 30)
    [[ -f $init/config.json ]] || "$DX" model with-gripper-tokens runs/init "$init" --seed 0
fi
train "teacher$sfx" teacher --clip-every 16 --init "$init" --steps "$TEACHER_STEPS" \
    --decay-steps "$TEACHER_DECAY" --batch-size 8 --lr 2e-4 --warmup-steps 30 --ema-decay 0.995 \
    --jepa-weight 0 --pairs 2 --pair-weight 3 "${plans[@]}" "${pathway[@]}" --checkpoint-every 50 \
    "${mix[@]}"
[[ -f runs/teacher${sfx}_model/config.json ]] || "$DX" model export "runs/teacher$sfx" \
    "runs/teacher${sfx}_model" --init "$init"
if [[ ! -e runs/student$sfx/cache ]]; then  # the same clips: the teacher's latent cache serves
    mkdir -p "runs/student$sfx"
    ln -s "../teacher$sfx/cache" "runs/student$sfx/cache"
fi
train "student$sfx" distill --clip-every 16 --init "runs/teacher${sfx}_model" \
    --steps "$DISTILL_STEPS" --batch-size 8 --warmup-steps 5 --ema-decay 0.9 --jepa-weight 0 \
    "${plans[@]}" --checkpoint-every 5 "${mix[@]}"
[[ -f runs/student${sfx}_d/config.json ]] || "$DX" model with-vae "runs/student$sfx/model" \
    "runs/student${sfx}_d" --vae runs/vae_d/model

# 4. Evaluation (the camera and plan poses are read from the model's record) and the benches.
if [[ ! -f eval$sfx/results.json ]]; then
    stage "evaluating runs/student${sfx}_d"
    "$DX" eval --student "runs/student${sfx}_d" --dataset ds_heldout --clips "$EVAL_CLIPS" \
        --clip-every 32 --candidates cands_heldout/*/*/ --out "eval$sfx"
fi
if [[ -n $MIX_CAMERA && -n $MIX_HELDOUT && -n $MIX_SETS && ! -f eval${sfx}_$MIX_CAMERA/results.json ]]
then
    stage "evaluating runs/student${sfx}_d on $MIX_CAMERA"
    "$DX" eval --student "runs/student${sfx}_d" --dataset "$MIX_HELDOUT" --clips "$EVAL_CLIPS" \
        --clip-every 32 --candidates "$MIX_SETS"/*/ --camera "$MIX_CAMERA" \
        --out "eval${sfx}_$MIX_CAMERA"
fi
stage "plan-choice benches"
(cd "$REPO" && PYTHONPATH=$REPO "$PY" -m bench.choice_margins "$WORK/eval$sfx/results.json")
(cd "$REPO" && PYTHONPATH=$REPO "$PY" -m bench.choice_ceiling --model "$WORK/runs/vae_d/model" \
    --candidates "$WORK"/cands_heldout/*/*/)
stage "done: $WORK/eval$sfx/results.md"
cat "eval$sfx/results.md"
