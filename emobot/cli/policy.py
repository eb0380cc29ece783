"""``emobot policy export DIR --algo NAME``: a study's chosen run as ONNX for ``emobot run``."""

from __future__ import annotations

import argparse

from emobot.cli._common import output_file, study_dir


def register(sub: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    p = sub.add_parser("policy", help="export learned policies")
    psub = p.add_subparsers(dest="policy_command", metavar="ACTION", required=True)
    e = psub.add_parser(
        "export",
        help="retrain a study's chosen run and write it as ONNX + JSON sidecar",
        description="Retrains the chosen run with its recorded seed on its fold's training "
        "subjects up to its scored step (or on all subjects with --full-data).",
    )
    e.add_argument("study", metavar="DIR", help="the study's results store")
    e.add_argument("--algo", required=True, help="algorithm (NFQ, DQN, DDQN, SAC, BCQ, CQL)")
    e.add_argument("--config", metavar="ID", help="configuration id (default: the Table III best)")
    e.add_argument("--fold", type=int, help="fold (default: the fold of lowest error)")
    e.add_argument(
        "--full-data", action="store_true", help="train on every subject instead of the fold"
    )
    e.add_argument("-o", "--output", required=True, metavar="FILE", help="the .onnx file to write")
    e.set_defaults(func=_export)


def _export(args: argparse.Namespace) -> int:
    from emobot.learning import export

    study_dir(args.study)
    output_file(args.output, option="-o")

    path, sidecar, _ = export.export_policy(
        args.study,
        args.algo,
        args.output,
        config_id=args.config,
        fold=args.fold,
        full_data=args.full_data,
    )
    check = sidecar["check"]
    v = (
        f", V̂ {check['reproduced_v_hat']:.4f} (study: {check['recorded_v_hat']:.4f})"
        if "reproduced_v_hat" in check
        else ""
    )
    print(
        f"{path}: {sidecar['run_id']} seed {sidecar['seed']}, {sidecar['n_steps']} steps{v}; "
        f"sidecar {path}.json"
    )
    return 0
