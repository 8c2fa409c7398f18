#!/bin/bash
# Table 1 under the update-matched protocol (the learner held to a quarter update per env step), one cell per
# call in the order given, so that the grid can be paused between cells: `touch runs/PAUSE` stops it before
# the next cell (finished cells are skipped on a rerun). Each recipe has its own grid folder.
# Usage: bash runs/table1_queue.sh stable|paper "petri_dish_delid:rl-cp:0 centrifuge_tube_load:graft:1 ..."
set -e
recipe=$1
case "$recipe" in stable | paper) ;; *) echo "usage: $0 stable|paper \"task:method:seed ...\"" >&2; exit 2 ;; esac
cd "$(dirname "$0")/.." && source .venv/bin/activate
export MUJOCO_GL=egl
grid=(--recipe "$recipe" --out "results/table1_${recipe}_ups0.25" --budget-steps 9000 --time-compression 2
  --updates-per-step 0.25)
for cell in $2; do
  IFS=: read -r task method seed <<< "$cell"
  if [ -e runs/PAUSE ]; then echo "paused before $task $method $seed"; exit 0; fi
  graft bench success "${grid[@]}" --tasks "$task" --methods "$method" --seeds "$seed"
  # A subset's call reports that subset only: rebuild the whole grid's table and curves.
  graft bench success "${grid[@]}" --report-only > /dev/null
done
