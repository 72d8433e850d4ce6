#!/usr/bin/env bash
# The language ablations: does the MA-VLCM use the prompt? Three critics, 3 seeds each, equal optimizer steps,
# trained on id-lang (terrains 0 and 1 x every constraint variant but keep_out_west, obeying and blind expert
# levels, planner hint off) and scored by `evaluate-critic prompt_swap=true` on id-lang-test, ood-lang-test
# (terrain 7) and heldout-lang-test (keep_out_west):
#   vlcm       the tiny MA-VLCM (LoRA) reading each episode's prompt;
#   constant   the same, pretrained and evaluated with one constant prompt (the language removed);
#   mlp-code   the observation MLP plus a one-hot code of the world's constraint (knowing it without words);
#   mlp        the observation MLP alone (knowing nothing of the constraint).
# The recipe is the one of the checkpoints `compare` serves (`marl-vlcm critic-protocol`'s `mc` cell with
# causal clips): the tiny-4tok backbone, causal clips with the previous actions (what MAPPO's critic=vlcm
# reads during a rollout, so the vlcm and mlp runs are also compare's critics for its language tasks),
# Monte-Carlo targets, lr 1e-3, 32 clips per episode, STEPS optimizer steps for both VLCMs and MLP_STEPS
# minibatches of 256 states for the MLPs (each its budget from `marl-vlcm pretrain-budget`).
#
#   ROOT=runs/language PY=.venv/bin/python bash benchmarks/language_ablations.sh
# (its table: benchmarks/results/language_ablations.{json,md,png}, by `marl-vlcm language-report`; REPORT_OUT=<prefix>
# writes it elsewhere)
#
# A minutes-long smoke of the whole script (not for results):
#   ROOT=/tmp/language-smoke SEEDS=0 STEPS=4 MLP_STEPS=4 TRAIN_EPISODES=9 CALIB_EPISODES=9 TEST_EPISODES=9 CLIPS=6 \
#   COLLECT_EXTRA="max_steps=10 pilot_episodes=0" PRETRAIN_EXTRA="model.gat_hidden=32 model.gat_heads=2 \
#   batch_size=4 micro_batch=2 data.workers=0 stats_clips=8 warmup_steps=1" REPORT_OUT=/tmp/language-smoke/report \
#   bash benchmarks/language_ablations.sh
#
# Finished steps are skipped on a rerun (collect and pretrain resume; an existing evaluation.json is kept).
set -euo pipefail
ROOT=${ROOT:-runs/language}
PY=${PY:-.venv/bin/python}
SEEDS=${SEEDS:-"0 1 2"}
STEPS=${STEPS:-2400}
MLP_STEPS=${MLP_STEPS:-750}
BACKBONE=${BACKBONE:-tiny-4tok}
CONSTANT_PROMPT=${CONSTANT_PROMPT:-"Jackal robots drive across offroad terrain."}
TRAIN_EPISODES=${TRAIN_EPISODES:-100}
CALIB_EPISODES=${CALIB_EPISODES:-50}
TEST_EPISODES=${TEST_EPISODES:-100}
CLIPS=${CLIPS:-200}
read -r -a COLLECT_EXTRA <<< "${COLLECT_EXTRA:-}"
read -r -a PRETRAIN_EXTRA <<< "${PRETRAIN_EXTRA:-}"
cli() { "$PY" -m marl_vlcm.cli "$@"; }

# 1. data: 100 training episodes per world (seed 0), 50 for calibration (seed 3), the test sets (100 each)
cli collect split=id-lang seed=0 "episodes=$TRAIN_EPISODES" "out_dir=$ROOT/data/train" "${COLLECT_EXTRA[@]}"
cli collect split=id-lang seed=3 "episodes=$CALIB_EPISODES" "out_dir=$ROOT/data/calib" "${COLLECT_EXTRA[@]}"
cli collect split=id-lang-test seed=1 "episodes=$TEST_EPISODES" "out_dir=$ROOT/data/id-test" "${COLLECT_EXTRA[@]}"
cli collect split=ood-lang-test seed=2 "episodes=$TEST_EPISODES" "out_dir=$ROOT/data/ood-test" "${COLLECT_EXTRA[@]}"
cli collect split=heldout-lang-test seed=2 "episodes=$TEST_EPISODES" "out_dir=$ROOT/data/heldout-test" \
    "${COLLECT_EXTRA[@]}"
for world in "$ROOT"/data/*/*/; do cli check-data "dir=$world"; done

# 2. pretraining
RECIPE=(model.adapters=lora "model.backbone=$BACKBONE" "steps=$STEPS" "checkpoint_every=$(((STEPS + 3) / 4))"
        data.clip.convention=causal data.clip.actions=previous data.clip.clips_per_episode=32 lr=1e-3 target=mc data.clip.bootstrap=false
        logger.wandb=false "${PRETRAIN_EXTRA[@]}")
DATA=("data.train=[$ROOT/data/train]" "data.calibration=[$ROOT/data/calib]")
resume() { [ -f "$1/trainer_state.pt" ] && echo true || echo false; }
for seed in $SEEDS; do
  run="$ROOT/vlcm/seed$seed"
  cli pretrain "${DATA[@]}" "${RECIPE[@]}" "seed=$seed" "run_dir=$run" "resume=$(resume "$run")"
  run="$ROOT/constant/seed$seed"
  cli pretrain "${DATA[@]}" "${RECIPE[@]}" "seed=$seed" "run_dir=$run" "resume=$(resume "$run")" \
      "data.clip.constant_prompt='$CONSTANT_PROMPT'"
  for code in true false; do  # the MLPs copy the VLCM card's data, gamma, horizon and target
    name=$([ "$code" = true ] && echo mlp-code || echo mlp)
    cli pretrain-mlp "like=$ROOT/vlcm/seed$seed/checkpoint" "constraint_code=$code" "steps=$MLP_STEPS" "seed=$seed" \
        "run_dir=$ROOT/$name/seed$seed"
  done
done

# 3. evaluation: the main table and the prompt swap, on the same 200 test clips per world
SPLITS="+splits={id: [$ROOT/data/id-test], ood: [$ROOT/data/ood-test], heldout: [$ROOT/data/heldout-test]}"
for critic in vlcm constant mlp-code mlp; do
  for seed in $SEEDS; do
    out="$ROOT/$critic/seed$seed/evaluation"
    [ -f "$out/evaluation.json" ] && continue
    cli evaluate-critic "checkpoint=$ROOT/$critic/seed$seed/checkpoint" "$SPLITS" prompt_swap=true "clips=$CLIPS" \
        bootstrap_resamples=2000 "run_dir=$out"
  done
done
echo "prompt-swap tables: $ROOT/*/seed*/evaluation/table.md (figures in evaluation.json, rows in prompt_swap.csv)"

# 4. the table over seeds, each ablation paired with the vlcm on one bootstrap of the test episodes
cli language-report "root=$ROOT" "seeds=[$(echo $SEEDS | tr ' ' ',')]" ${REPORT_OUT:+"out=$REPORT_OUT"}
