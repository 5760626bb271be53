#!/usr/bin/env bash
# The README's main command: the whole MoTVLA pipeline on the embedded default, on CPU.
#   1. set-up (.venv on first use)
#   2. data: procedural shapes VQA + motion-planned ManiSkill demos (generated once, cached in data/default/)
#   3. stage 1: domain-expert SFT (stages/de_sft.yaml) -> runs/de_sft/checkpoints/last.ckpt
#   4. the h^DE feature cache of the PickCube-v1 episodes (runs/features/)
#   5. stage 2: the action expert's diffusion policy, privileged-state variant (stages/ae_dp_privileged.yaml)
#   6. closed-loop evaluation on 50 unseen PickCube-v1 seeds (runs/eval/)
# and ends by printing the reasoning metrics and the success rates. Extra arguments go to both `motvla fit`s
# (e.g. --trainer.max_steps 100 for a quick look).
set -euo pipefail
cd "$(dirname "$0")/.."
scripts/setup.sh
M=.venv/bin/motvla
SECONDS=0
$M data default --out data/default
$M fit --config stages/de_sft.yaml "$@"
for split in train val; do
  $M data cache-features --checkpoint runs/de_sft/checkpoints/last.ckpt \
    --shards "data/default/maniskill/PickCube-v1/episodes/$split" --out "runs/features/PickCube-v1/$split"
done
$M fit --config stages/ae_dp_privileged.yaml "$@"
$M evaluate runs/ae_dp_privileged/checkpoints/last.ckpt --episodes "${MOTVLA_EVAL_EPISODES:-50}" --videos 2 \
  --out runs/eval | tee runs/eval.txt
echo
echo "================ motvla pipeline on the embedded default: done in $((SECONDS / 60)) min $((SECONDS % 60)) s"
if [[ -f runs/de_sft/reasoning_metrics.txt ]]; then
  cat runs/de_sft/reasoning_metrics.txt
else  # a short run (e.g. --trainer.max_steps 100) ends before stage 1's first validation
  echo "(no stage-1 validation ran: fewer steps than trainer.val_check_interval; no reasoning metrics)"
fi
echo
echo "closed-loop success (stage 2, privileged-state variant, unseen seeds):"
grep -A5 "^task" runs/eval.txt
