#!/usr/bin/env bash
# Convert one dataset on a SLURM job array, one slice of its sequences per array task, then merge the slices.
# See docs/scale.md. Two steps, the second after the whole array succeeded:
#
#   job=$(sbatch --parsable --array=0-7 scripts/slurm_convert.sh convert trajnetpp /data/raw/trajnetpp /data/out)
#   sbatch --dependency=afterok:$job scripts/slurm_convert.sh merge /data/out
#
# convert DATASET RAW OUT [OPTIONS...]: array task I of K (SLURM_ARRAY_TASK_ID, SLURM_ARRAY_TASK_COUNT) converts
#   the I-th of K contiguous slices of the sorted sequence list (`--num-shards K --shard-index I`) into
#   OUT.parts/shard-I, with --workers SLURM_CPUS_PER_TASK. OPTIONS go to `unihumotion convert` as they are; give
#   every task the same ones. A requeued task converts its slice again (--overwrite), a failed one leaves its
#   folder as it was.
# merge OUT: joins OUT.parts/shard-0 ... shard-(K-1) into OUT (`unihumotion merge`, no re-encoding), validates
#   it, then removes OUT.parts. K is NUM_SHARDS if set, else the number of shard folders; a missing one is an
#   error. OUT must be new or empty.
#
# UNIHUMOTION overrides the command (default: unihumotion on PATH, e.g. "/opt/venv/bin/unihumotion");
# PARTS overrides the folder of the slices (default: OUT.parts, next to OUT on the same filesystem, so that
# merge links the track shards instead of copying them).
#
#SBATCH --job-name=unihumotion-convert
#SBATCH --cpus-per-task=2
#SBATCH --mem=8G
#SBATCH --time=04:00:00
#SBATCH --output=%x-%A_%a.log
set -euo pipefail

die() { echo "error: $*" >&2; exit 2; }
read -r -a UH <<< "${UNIHUMOTION:-unihumotion}"

step=${1:-}
[ $# -gt 0 ] && shift
case "$step" in
  convert)
    [ $# -ge 3 ] || die "usage: $0 convert DATASET RAW OUT [OPTIONS...]"
    dataset=$1 raw=$2 out=${3%/}
    shift 3
    index=${SLURM_ARRAY_TASK_ID:?run as a job array task (sbatch --array=0-K-1), or set SLURM_ARRAY_TASK_ID}
    count=${SLURM_ARRAY_TASK_COUNT:?set SLURM_ARRAY_TASK_COUNT (the number of array tasks)}
    parts=${PARTS:-$out.parts}
    mkdir -p "$parts"
    "${UH[@]}" convert "$dataset" "$raw" "$parts/shard-$index" --num-shards "$count" --shard-index "$index" \
      --workers "${SLURM_CPUS_PER_TASK:-1}" --overwrite --no-progress "$@"
    ;;
  merge)
    [ $# -eq 1 ] || die "usage: $0 merge OUT"
    out=${1%/}
    parts=${PARTS:-$out.parts}
    [ -d "$parts" ] || die "$parts: no slices to merge (run the convert array first)"
    count=${NUM_SHARDS:-$(find "$parts" -mindepth 1 -maxdepth 1 -type d -name 'shard-*' | wc -l)}
    [ "$count" -ge 1 ] || die "$parts: no shard-* folders"
    inputs=()
    for ((i = 0; i < count; i++)); do
      [ -f "$parts/shard-$i/manifest.json" ] || die "$parts/shard-$i: missing (did array task $i fail?)"
      inputs+=("$parts/shard-$i")
    done
    "${UH[@]}" merge "${inputs[@]}" "$out"
    "${UH[@]}" validate "$out" --no-progress
    rm -rf "$parts"
    ;;
  *)
    die "usage: $0 convert DATASET RAW OUT [OPTIONS...] | merge OUT"
    ;;
esac
