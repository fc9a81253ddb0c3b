#!/usr/bin/env bash
# Assembles a pipeline run's REPORT.md (stdout) from what the stages wrote into DIR.
set -euo pipefail
dir=$1
rel() { realpath --relative-to="$dir" "$1"; }
echo "# defgrasp run report"
echo
echo "Run directory: \`$dir\` (tables are Parquet files beside this report)."
echo
if [ -f "$dir/tables.md" ]; then
  cat "$dir/tables.md"
  echo
fi
if [ -f "$dir/model/loss.png" ]; then
  echo "## Training"
  echo
  echo "![loss curve]($(rel "$dir/model/loss.png"))"
  echo
  if [ -f "$dir/model/learning.png" ]; then
    echo "Learning curve: the ranking τ of the held-out grasps (largest force, per object and modulus) against training seconds."
    echo
    echo "![learning curve]($(rel "$dir/model/learning.png"))"
    echo
  fi
fi
shopt -s nullglob
plots=("$dir"/plots/*.png)
if [ ${#plots[@]} -gt 0 ]; then
  echo "## Plots"
  echo
  for p in "${plots[@]}"; do echo "![$(basename "$p" .png)]($(rel "$p"))"; echo; done
fi
fields=("$dir"/fields/*.png)
if [ ${#fields[@]} -gt 0 ]; then
  echo "## Fields on one test grasp (true | predicted | error)"
  echo
  for p in "${fields[@]}"; do echo "![$(basename "$p" .png)]($(rel "$p"))"; echo; done
  vtus=("$dir"/fields/*.vtu)
  [ ${#vtus[@]} -gt 0 ] && echo "ParaView: open \`$(rel "${vtus[0]}")\` (point fields stress_true, stress_pred, displacement_*)." && echo
fi
refine=("$dir"/refine/*.png)
if [ ${#refine[@]} -gt 0 ]; then
  echo "## Grasp refinement"
  echo
  [ -f "$dir/refine/table.md" ] && cat "$dir/refine/table.md" && echo
  for p in "${refine[@]}"; do echo "![$(basename "$p" .png)]($(rel "$p"))"; echo; done
fi
