#!/usr/bin/env bash
# The paper's Figs. 2, 3/4, 7, 8 and 9 on the real SHREC'11, into reports/figures/ (PNGs, one
# JSON per figure, README.md with each caption, command, git commit and machine), each figure a
# kind=figure MLflow run (conf/experiment/figures.yaml, conf/figure/).
#
#   GWCNN_DATA=../shared/data bash scripts/make_figures.sh
#   GWCNN_DATA=../shared/data D0_STORE=sqlite:///outputs/fast/mlflow.db bash scripts/make_figures.sh
#   ONLY=cheap GWCNN_DATA=../shared/data bash scripts/make_figures.sh       # Figs. 2-4 only
#
# Settings: PROFILE=fast (n = 500 points, 32x32 grid, 50 cold iterations: the fast tables'
# settings, so the figures read the Γ maps those cells cached), one job at a time with 2 torch
# threads. Figs. 7-9 take the learned D0 of the split10_learned cell (same profile, seed 0)
# from D0_STORE, the store the table sweep logged to; without one, Fig. 7 learns D0 with the
# cell's Siamese settings and Figs. 8-9 reuse it.
#
# Environment:
#   STORE           MLflow store of the figure runs (default: sqlite:///mlflow.db)
#   D0_STORE        store holding the split10_learned run (default: STORE)
#   PROFILE         fast (default), paper or smoke
#   FIGURES_DIR     where the PNGs and README go (default: reports/figures)
#   ONLY            "cheap": Figs. 2, 3 and 4 only (no learned D0 needed)
#   GAMMA_READONLY  a Γ cache to read but never write; the figures then write theirs under
#                   outputs/figures/gamma (e.g. GAMMA_READONLY=.cache/gwcnn/gamma while a sweep
#                   owns that cache)
#
# Time on this 2-core Xeon (n = 500), measured while another 2-job sweep held both cores:
# Figs. 2-4 3 min in all (Fig. 2 5 s; Figs. 3/4 160 s, 20 Adam steps of 2.4 s with 2 threads
# under that load, 0.75 s with 1 thread; each job also ~10 s of start-up and dataset check).
# Figs. 7-9 with the table run's D0 and its cached maps: about a minute each for 7 and 8, 2-3
# min for 9 (100 classifier epochs). Without a table run: + ~20 min to learn D0 (4 cold
# Siamese epochs of 300 shapes) and ~5 min of cold maps at it (600 shapes), on a free machine.
set -euo pipefail
cd "$(dirname "$0")/.."

export GWCNN_DATA=${GWCNN_DATA:-../shared/data}
STORE=${STORE:-sqlite:///mlflow.db}
D0_STORE=${D0_STORE:-$STORE}
PROFILE=${PROFILE:-fast}
FIGURES_DIR=${FIGURES_DIR:-reports/figures}
RUN=.venv/bin/gwcnn-run
PY=.venv/bin/python
[ -x "$RUN" ] || { RUN=gwcnn-run; PY=python; }

common=(profile="$PROFILE" hydra/launcher=basic resources.torch_threads=2
        paths.figures_dir="$FIGURES_DIR" tracking.uri="$STORE")
if [ -n "${GAMMA_READONLY:-}" ]; then
    common+=(paths.gamma_dir=outputs/figures/gamma "paths.gamma_readonly=[$GAMMA_READONLY]"
             paths.figures_d0_dir=outputs/figures/d0)
fi

"$RUN" -m experiment=figures figure=fig2,fig3_4 "${common[@]}" \
    hydra.sweep.dir="outputs/figures/sweep-$PROFILE-cheap"
if [ "${ONLY:-}" != "cheap" ]; then
    "$RUN" -m experiment=figures figure=fig7,fig8,fig9 tracking.d0_uri="$D0_STORE" \
        "${common[@]}" hydra.sweep.dir="outputs/figures/sweep-$PROFILE-learned"
fi
"$PY" -c "import sys; from gwcnn_repro.figures import write_readme; write_readme(sys.argv[1])" \
    "$FIGURES_DIR"
