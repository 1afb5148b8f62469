"""``offshift datasets list | info | build``: what is local, what a dataset holds, make one from a card."""

from __future__ import annotations

import argparse
import json
import sys
from typing import Any


def register(subparsers: argparse._SubParsersAction) -> None:
    p = subparsers.add_parser(
        "datasets",
        help="list local datasets and cards, show a dataset, build one from a card",
        description="Local Minari datasets and the dataset cards in datasets/: list them, inspect one, build one.",
    )
    sub = p.add_subparsers(dest="datasets_command", metavar="ACTION")
    sub.required = True

    pl = sub.add_parser("list", help="local Minari datasets and dataset cards (built or not)",
                        description="List the Minari datasets in the local root (MINARI_DATASETS_PATH) and every "
                        "dataset card in datasets/, with whether it is built or shipped.")
    pl.add_argument("--json", action="store_true", help="print JSON instead of tables")
    pl.set_defaults(func=run_list)

    pi = sub.add_parser("info", help="size, episodes, returns, reward range, provenance of one dataset",
                        description="Show a dataset: a .hdf5 path, a Minari id or folder, or a card name.")
    pi.add_argument("target", metavar="ID_OR_PATH")
    pi.add_argument("--json", action="store_true", help="print the summary as JSON")
    pi.add_argument("--allow-nonfinite", action="store_true", help="accept NaN/inf rewards")
    pi.set_defaults(func=run_info)

    pb = sub.add_parser("build", help="generate a card's dataset into the local Minari root",
                        description="Generate the dataset a card describes (deterministic, seeded), verify its "
                        "checksum against the card, and write it into the local Minari root.")
    pb.add_argument("name", metavar="NAME", help="card name (datasets/NAME.toml)")
    pb.add_argument("--force", action="store_true", help="rebuild even if the dataset exists")
    pb.add_argument("--d4rl", metavar="PATH", default=None,
                    help="also write the data as a (gzip-compressed) D4RL .hdf5 file, e.g. a shipped file")
    pb.add_argument("--checkpoint", metavar="PT", default=None,
                    help="replay cards: read the buffer from this checkpoint instead of the card's run_checkpoint")
    pb.add_argument("--no-progress", action="store_true", help="no progress bar")
    pb.set_defaults(func=run_build)

    pe = sub.add_parser("export-policy", help="write a trained TD3-family actor as a behaviour-policy .npz",
                        description="Read the actor of an `offshift online` checkpoint (td3, ensemble-td3, rrs; "
                                    "bootstrapped-td3 with --head) and write it in the .npz behaviour-policy "
                                    "format that dataset cards load without unpickling.")
    pe.add_argument("checkpoint", help="a checkpoint file (OUT/checkpoints/step_*.pt)")
    pe.add_argument("--out", required=True, help="destination .npz")
    pe.add_argument("--head", type=int, default=0, help="actor member to export (default 0)")
    pe.add_argument("--force", action="store_true", help="replace an existing --out")
    pe.set_defaults(func=run_export_policy)

    ps = sub.add_parser("suite", help="make a D4RL-style suite (medium, expert, ...) from one TD3 run",
                        description="Pick the expert (best evaluation) and medium (1/3 to 1/2 of the expert's return) "
                                    "checkpoints of an `offshift online --algo td3` run, export both actors to "
                                    "datasets/policies/, write the medium, expert, medium-replay, medium-expert, "
                                    "imitate and imperfect cards (full size and -10k), and ship the -10k data with "
                                    "checksums (rules: offshift/collect/suite.py).")
    ps.add_argument("run", metavar="RUN", help="the run's --out folder (eval.csv, checkpoints/, records/)")
    ps.add_argument("--name", required=True, help="suite prefix, e.g. hopper (needs datasets/NAME-random.toml)")
    ps.add_argument("--run-as", default=None, metavar="PATH",
                    help="the run folder as the cards name it, relative to the project root (default runs/RUN_NAME)")
    ps.add_argument("--train-command", default=None,
                    help="the command that trained RUN, for the cards (default: read from RUN's run record)")
    ps.add_argument("--notes", default="", help="a remark for every card's [policy_info] (e.g. why the run stopped)")
    ps.add_argument("--expert-step", type=int, default=None, help="use this checkpoint as the expert")
    ps.add_argument("--medium-step", type=int, default=None, help="use this checkpoint as the medium policy")
    ps.add_argument("--no-ship", action="store_true", help="write cards and policies only; generate nothing")
    ps.add_argument("--build-full", action="store_true",
                    help="also generate the full-size cards once to write their checksums (1M steps each)")
    ps.add_argument("--force", action="store_true", help="replace an existing suite's cards and policies")
    ps.set_defaults(func=run_suite)


def _local_datasets(root: Any) -> tuple[dict[str, dict[str, Any]], dict[str, str]]:
    """Every dataset folder under the Minari root (``<id>/data/``): readable metadata by id, and the
    problem of each one whose ``metadata.json`` is missing or unreadable (shown, not hidden)."""
    import os
    from pathlib import Path

    local: dict[str, dict[str, Any]] = {}
    broken: dict[str, str] = {}
    root = Path(root)
    if not root.is_dir():
        return local, broken
    for folder, dirs, _files in os.walk(root):
        here = Path(folder)
        if len(here.relative_to(root).parts) > 8:
            dirs[:] = []
            continue
        if "data" not in dirs or here == root:
            continue
        dirs[:] = [d for d in dirs if d != "data"]
        dataset_id = here.relative_to(root).as_posix()
        meta = here / "data" / "metadata.json"
        try:
            raw = json.loads(meta.read_text())
        except FileNotFoundError:
            broken[dataset_id] = f"{meta}: no metadata.json"
            continue
        except (OSError, ValueError, RecursionError) as exc:
            reason = " ".join(str(exc).split())[:120]
            broken[dataset_id] = f"{meta}: unreadable metadata.json ({type(exc).__name__}: {reason})"
            continue
        if not isinstance(raw, dict):
            broken[dataset_id] = f"{meta}: metadata.json is not a JSON object"
            continue
        local[dataset_id] = raw
    return dict(sorted(local.items())), dict(sorted(broken.items()))


def _cards_and_problems() -> tuple[list[Any], dict[str, str]]:
    """Every card that loads, and the error of each one that does not (one bad card hides no other)."""
    from offshift.data.cards import datasets_dir, load_card
    from offshift.errors import OffshiftError

    folder = datasets_dir()
    cards, problems = [], {}
    for path in sorted(folder.glob("*.toml")) if folder.is_dir() else ():
        try:
            cards.append(load_card(path))
        except (OffshiftError, UnicodeDecodeError, RecursionError) as exc:
            problems[path.stem] = str(exc) if isinstance(exc, OffshiftError) else f"{path}: {type(exc).__name__}"
    return cards, problems


def run_list(args: argparse.Namespace) -> int:
    from offshift.data.cards import datasets_dir
    from offshift.data.minari_io import minari_root

    root = minari_root()
    local, broken = _local_datasets(root)
    cards, bad_cards = _cards_and_problems()
    for problem in [*broken.values(), *bad_cards.values()]:
        print(f"offshift datasets: warning: {problem}", file=sys.stderr)
    card_rows = []
    for c in cards:
        built = (root / c.dataset_id / "data").is_dir()
        shipped = c.shipped_path is not None and c.shipped_path.is_file()
        card_rows.append({"name": c.name, "dataset_id": c.dataset_id, "env_id": c.env_id, "policy": c.policy_label,
                          "transitions": c.transitions, "built": built, "shipped": str(c.shipped) if shipped else None,
                          "policy_info": _policy_infos(c)})
    if args.json:
        out = {
            "minari_root": str(root),
            "local": [{"dataset_id": k, "episodes": v.get("total_episodes"), "steps": v.get("total_steps"),
                       "size_mb": v.get("dataset_size"), "format": v.get("data_format")} for k, v in local.items()]
            + [{"dataset_id": k, "error": e} for k, e in broken.items()],
            "cards": card_rows + [{"name": k, "error": e} for k, e in bad_cards.items()],
        }
        print(json.dumps(out, indent=2))
        return 0
    print(f"Local Minari datasets ({root}):")
    if not local and not broken:
        print("  (none)")
    rows = [[k, str(v.get("data_format", "?")), _count(v.get("total_episodes")), _count(v.get("total_steps")),
             f"{v.get('dataset_size', 0)} MB"] for k, v in local.items()]
    rows += [[k, "unreadable", "?", "?", "?"] for k in broken]
    _table(["id", "format", "episodes", "steps", "size"], rows)
    print(f"\nDataset cards ({datasets_dir()}):")
    if not card_rows and not bad_cards:
        print("  (none)")
    _table(["card", "dataset id", "env", "policy", "policy return", "transitions", "status"],
           [[r["name"], r["dataset_id"], r["env_id"], r["policy"],
             " / ".join(f"{i['mean_return']:.6g}" for i in r["policy_info"]) or "-", _count(r["transitions"]),
             "built" if r["built"] else f"shipped: {r['shipped']}" if r["shipped"] else "not built"]
            for r in card_rows] + [[name, "-", "-", "-", "-", "-", "invalid card (see warning)"] for name in bad_cards])
    return 0


def _policy_infos(card: Any) -> list[dict[str, Any]]:
    """Each part's ``[policy_info]`` as a dict (``datasets list --json``)."""
    import dataclasses

    infos = [card.policy_info] if card.source == "replay" else [p.policy_info for p in card.parts]
    return [dataclasses.asdict(i) for i in infos if i is not None]


def _count(n: Any) -> str:
    try:
        n = int(n)
    except (TypeError, ValueError):  # absent, or a hostile metadata.json
        return "?"
    return f"{n / 1e6:.3g}M" if n >= 1_000_000 else f"{n / 1e3:.3g}k" if n >= 10_000 else str(n)


def _table(header: list[str], rows: list[list[str]]) -> None:
    if not rows:
        return
    widths = [max(len(str(x)) for x in col) for col in zip(header, *rows)]
    for line in [header, *rows]:
        print("  " + "  ".join(str(x).ljust(w) for x, w in zip(line, widths)).rstrip())


def run_info(args: argparse.Namespace) -> int:
    from offshift.data import io
    from offshift.data.cards import get_card

    resolved = io.resolve(args.target)
    card = get_card(resolved.card) if resolved.card else None
    data = io.load(args.target, allow_nonfinite=args.allow_nonfinite)
    if len(data) == 0:
        from offshift.errors import DatasetError

        raise DatasetError(f"{data.meta.source or args.target}: has no transitions (an empty dataset)")
    s = data.summary()
    if args.json:
        if card is not None:
            s = {**s, "card": card.name, "policy_info": _policy_infos(card)}
        print(json.dumps(s, indent=2, default=str))
        return 0
    lines = [
        f"dataset     {s['dataset_id'] or '-'}",
        f"source      {s['source']}",
        f"env         {s['env_id'] or '-'}",
        f"size        {s['transitions']} transitions, {s['episodes']} episodes; "
        f"obs {tuple(s['observation_shape'])} {data.observations.dtype}, "
        f"act {tuple(s['action_shape'])} {data.actions.dtype}",
        f"ends        {s['terminations']} terminations, {s['truncations']} truncations",
        f"ep. length  {_stat(s['episode_length'])}",
        f"ep. return  {_stat(s['episode_return'])}",
        f"rewards     [{_g(s['reward_min'])}, {_g(s['reward_max'])}] ({data.rewards.dtype})",
        f"reference   min {_g(s['ref_min_score'])}, max {_g(s['ref_max_score'])}"
        + (f" ({s['ref_source']})" if s["ref_source"] else ""),
        f"checksum    {s['checksum']}",
    ]
    if data.extras:
        lines.append(f"extras      {', '.join(sorted(data.extras))}")
    if card is not None:
        lines.append(f"card        {card.path}")
        lines += [f"  {line}" for line in card.policy_lines()]
    if s["provenance"]:
        lines.append("provenance")
        for i, step in enumerate(s["provenance"]):
            desc = ", ".join(f"{k}={v}" for k, v in step.items() if k != "op")
            lines.append(f"  {i + 1}. {step.get('op', '?')}: {desc}")
    print("\n".join(lines))
    return 0


def _g(x: Any) -> str:
    return "-" if x is None else f"{x:.6g}"


def _stat(st: Any) -> str:
    if not st:
        return "-"
    return f"mean {st['mean']:.6g}, std {st['std']:.4g}, min {st['min']:.6g}, max {st['max']:.6g}"


def run_build(args: argparse.Namespace) -> int:
    from offshift.collect.generate import build
    from offshift.data.cards import get_card

    card = get_card(args.name)
    path, data = build(card, force=args.force, progress=not args.no_progress and sys.stderr.isatty(),
                       d4rl_path=args.d4rl, checkpoint=args.checkpoint)
    print(f"built {card.dataset_id} at {path}: {len(data)} transitions, {data.num_episodes} episodes, "
          f"checksum {data.checksum()}")
    if card.checksum is None:
        print(f"note: card {card.path} has no checksum; add: checksum = \"{data.checksum()}\"")
    if args.d4rl:
        print(f"wrote D4RL copy {args.d4rl}")
    return 0


def run_suite(args: argparse.Namespace) -> int:
    from offshift.collect.suite import write_suite

    medium, expert, cards = write_suite(args.run, args.name, run_as=args.run_as, expert_step=args.expert_step,
                                        medium_step=args.medium_step, ship=not args.no_ship,
                                        build_full=args.build_full, force=args.force, command=args.train_command,
                                        notes=args.notes)
    print(f"wrote {len(cards)} cards: " + ", ".join(p.stem for p in cards))
    return 0


def run_export_policy(args: argparse.Namespace) -> int:
    from offshift.policies import export_actor

    layers = export_actor(args.checkpoint, args.out, head=args.head, force=args.force)
    print(f"wrote {args.out}: {len(layers)} layers " + " -> ".join(str(w.shape[0]) for w, _ in layers)
          + f" -> {layers[-1][0].shape[1]}")
    return 0
