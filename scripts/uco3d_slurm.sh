#!/usr/bin/env bash
# Convert uCO3D with a Slurm job array: one array task per part, then one merge job.
#
#   scripts/uco3d_slurm.sh UCO3D_ROOT OUT PARTS [converter arguments...]
#
# e.g. scripts/uco3d_slurm.sh /data/uco3d s3://bucket/uco3d-v24 100 --views 24 --size 512
#
# OUT is a folder every node sees (a shared file system) or a URL (s3://bucket/prefix). The
# set-list index is built first, in OUT (for a URL: in each node's temporary folder, on first
# use). Array task I converts the shards of part I/PARTS with one process per CPU it was given;
# a failed or killed task is rerun alone with the same command (it keeps its finished shards):
#   sbatch --array=I ... (the same --wrap)   or   python -m data_prep.uco3d ... --part I/PARTS
# The merge job starts once every array task has succeeded (afterok), checks every shard once
# and writes OUT/manifest.json.
#
# Environment: SET_LIST (all-categories), SUBSET (train), CPUS_PER_TASK (16), SBATCH_ARGS (extra
# sbatch options such as "--account=x --partition=cpu"). Resources are examples.
set -euo pipefail
if [[ $# -lt 3 ]]; then
  echo "usage: $0 UCO3D_ROOT OUT PARTS [converter arguments...]" >&2
  exit 2
fi
ROOT=$1 OUT=$2 PARTS=$3
shift 3
SET_LIST=${SET_LIST:-all-categories}
SUBSET=${SUBSET:-train}
CPUS=${CPUS_PER_TASK:-16}
read -r -a SBATCH_EXTRA <<< "${SBATCH_ARGS:-}"
INPUT=(--root "$ROOT" --set-list "$SET_LIST" --subset "$SUBSET" --out "$OUT")
printf -v CONVERT '%q ' python -m data_prep.uco3d "${INPUT[@]}" --workers "$CPUS" "$@"
printf -v MERGE '%q ' python -m data_prep.uco3d merge --out "$OUT" --subset "$SUBSET"

python -m data_prep.uco3d index "${INPUT[@]}"

ARRAY_JOB=$(sbatch --parsable "${SBATCH_EXTRA[@]}" \
  --job-name=uco3d-convert \
  --array=0-$((PARTS - 1)) \
  --cpus-per-task="$CPUS" \
  --mem-per-cpu=3G \
  --time=12:00:00 \
  --output=uco3d-convert-%A_%a.log \
  --wrap="${CONVERT}--part \$SLURM_ARRAY_TASK_ID/\$SLURM_ARRAY_TASK_COUNT")
ARRAY_JOB=${ARRAY_JOB%%;*}

MERGE_JOB=$(sbatch --parsable "${SBATCH_EXTRA[@]}" \
  --job-name=uco3d-merge \
  --dependency=afterok:"$ARRAY_JOB" \
  --cpus-per-task=8 \
  --time=02:00:00 \
  --output=uco3d-merge-%j.log \
  --wrap="$MERGE")
echo "array job $ARRAY_JOB ($PARTS parts), merge job ${MERGE_JOB%%;*}" >&2
