#!/bin/bash
# Table 1 under the stable recipe, one cell per call in the order given, so that the grid can be paused
# between cells: `touch runs/PAUSE` stops it before the next cell (finished cells are skipped on a rerun).
# Usage: bash runs/table1_stable_queue.sh "petri_dish_delid:1 centrifuge_tube_load:1 ..."
cd "$(dirname "$0")/.." && source .venv/bin/activate
export MUJOCO_GL=egl
grid=(--recipe stable --out results/table1_stable --budget-steps 9000 --time-compression 2)  # as runs/table1_stable.sh
for cell in $1; do
  task=${cell%%:*}; seed=${cell##*:}
  for method in rl-fm rl-cp graft-union graft; do
    if [ -e runs/PAUSE ]; then echo "paused before $task $method $seed"; exit 0; fi
    graft bench success "${grid[@]}" --tasks "$task" --methods "$method" --seeds "$seed"
    # A subset's call reports that subset only: rebuild the whole grid's table and curves.
    graft bench success "${grid[@]}" --report-only > /dev/null
  done
done
