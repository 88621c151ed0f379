"""``gwcnn-bench``: every benchmark of the project, one subcommand each, one dispatch table.

Each figure is measured in the run that prints it (ours beside POT, dense beside factored), and
``--report`` writes the table with its provenance (command, git commit, machine).

    gwcnn-bench gw              GW layer: ours against POT, forward and backward
    gwcnn-bench train           Siamese and classifier epochs on SHREC'11, peak RSS
    gwcnn-bench modelnet        Table 4's stages on a ModelNet subset, peak RSS per stage
    gwcnn-bench preprocess      all SHREC'11 meshes cold into a fresh cache, then from it
    gwcnn-bench dataset-memory  memory of a lazy pass over SHREC'11
    gwcnn-bench step-memory     peak RSS over consecutive Siamese steps
    gwcnn-bench factors         the Siamese stage with and without Schur factors in the store
"""

from __future__ import annotations

import argparse
import importlib

#: subcommand -> module of gwcnn_repro.bench; each module's add_parser(sub) registers its
#: arguments and sets ``run`` (args -> exit code).
COMMANDS = {
    "gw": "gw",
    "train": "train",
    "modelnet": "modelnet",
    "preprocess": "preprocess",
    "dataset-memory": "dataset_memory",
    "step-memory": "step_memory",
    "factors": "factors",
}


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="gwcnn-bench", description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = parser.add_subparsers(dest="cmd", required=True)
    for module in COMMANDS.values():
        importlib.import_module(f"gwcnn_repro.bench.{module}").add_parser(sub)
    args = parser.parse_args(argv)
    return int(args.run(args) or 0)
