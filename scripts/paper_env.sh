# The campaign's folders, for scripts/paper_resume.sh and scripts/paper_stop.sh (sourced from the
# repository root): the lanes' clone, the store and logs, the caches; beside this checkout unless
# CLONE, RUNS, CACHE say otherwise.
here="$PWD"
clone="$(realpath -m "${CLONE:-../paper}")"
runs="$(realpath -m "${RUNS:-../runs/paper}")"
cache="$(realpath -m "${CACHE:-../cache}")"
