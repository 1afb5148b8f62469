"""``offshift relabel``: write a copy of a dataset with rewards ``k*r + b``.

A thin shell over :func:`offshift.data.load` -> :func:`offshift.relabel.relabel` ->
:func:`offshift.data.save`. Only rewards change; the provenance records source, checksum,
k, b, mode and gamma. DEST is written to a temporary path and renamed into place.
"""

from __future__ import annotations

import argparse
import os
from pathlib import Path

from offshift.data.io import Resolved
from offshift.errors import ConfigError, DatasetError
from offshift.relabel import TERMINAL_MODES, check_reshift, check_shift_args


def register(subparsers: argparse._SubParsersAction) -> None:
    p = subparsers.add_parser(
        "relabel",
        help="write a copy of a dataset with rewards r' = k*r + b",
        description=(
            "Relabel an offline dataset's rewards to r' = k*r + b and write a new dataset; every other "
            "array is copied bit-identically and the source is never modified. "
            "'plain' shifts every reward (the paper's shift; in a task that terminates a positive b is also "
            "a survival bonus). 'absorbing' treats a termination as entering an absorbing state that keeps "
            "paying b: terminating transitions get k*r + b/(1-gamma), which keeps the optimal policy and "
            "makes Q' = k*Q + b/(1-gamma) exactly."
        ),
    )
    p.add_argument("source", metavar="SOURCE",
                   help="a .hdf5 file (D4RL), a Minari id or folder, or a dataset card name")
    p.add_argument("--shift", "-b", type=float, required=True, metavar="B", help="additive shift b")
    p.add_argument("--scale", "-k", type=float, default=1.0, metavar="K", help="reward scale k > 0 (default 1)")
    p.add_argument(
        "--terminal-mode",
        choices=TERMINAL_MODES,
        default="plain",
        help="plain: every reward k*r+b; absorbing: terminating transitions k*r + b/(1-gamma) (default plain)",
    )
    p.add_argument("--gamma", type=float, default=None, metavar="G", help="discount in (0, 1), required by absorbing")
    p.add_argument(
        "--out",
        "-o",
        metavar="DEST",
        default=None,
        help="a .hdf5 path (D4RL) or a Minari id (namespace/name-vN); default: derived from SOURCE and the shift",
    )
    p.add_argument(
        "--format", choices=("minari", "d4rl"), default=None, help="output format (default: from DEST, else SOURCE's)"
    )
    p.add_argument(
        "--data-format", choices=("hdf5", "arrow"), default=None, help="Minari backend (default: SOURCE's, else hdf5)"
    )
    p.add_argument("--force", action="store_true", help="replace an existing DEST")
    p.add_argument("--allow-nonfinite", action="store_true", help="accept NaN/inf rewards in SOURCE")
    p.add_argument(
        "--allow-reshift",
        action="store_true",
        help="relabel SOURCE even if its provenance already records a relabel (the shifts compose)",
    )
    p.set_defaults(func=run)


def _num(x: float) -> str:
    """A number as Minari-id-safe text: 0.5 -> 0p5, 1e-05 -> 1em05, 0.1000001 -> 0p1000001.

    Every digit of the shortest round-trip form (``repr``): two different shifts never derive
    the same name (``:g`` kept six digits, so ``0.1000001`` named ``0.1``'s dataset).
    """
    text = repr(float(x))
    text = text[:-2] if text.endswith(".0") else text
    return text.replace(".", "p").replace("-", "m").replace("+", "")


def shift_tag(shift: float, scale: float = 1.0, terminal_mode: str = "plain", gamma: float | None = None) -> str:
    """``shift-plus8``, ``scale2-shift-minus0p5-absorbing-gamma0p99``: names that say the relabel."""
    parts = [] if scale == 1.0 else [f"scale{_num(scale)}"]
    parts.append(f"shift-{'minus' if shift < 0 else 'plus'}{_num(abs(shift))}")
    if terminal_mode == "absorbing":
        parts.append(f"absorbing-gamma{_num(gamma if gamma is not None else float('nan'))}")
    return "-".join(parts)


def derived_dest(source_id: str | None, source_path: Path | None, fmt: str, tag: str) -> str:
    """Default DEST: the source's id/file name with the shift tag added."""
    from offshift.data.minari_io import check_dataset_id

    if fmt == "minari":
        if source_id:
            ns, name, version = check_dataset_id(source_id)
            return f"{ns + '/' if ns else ''}{name}-{tag}-v{version}"
        stem = source_path.stem if source_path is not None else "dataset"
        safe = "".join(c if c.isalnum() or c in "-_" else "-" for c in stem)
        return f"offshift/{safe}-{tag}-v0"
    if source_path is not None and source_path.suffix in (".hdf5", ".h5"):
        return str(source_path.with_name(f"{source_path.stem}-{tag}{source_path.suffix}"))
    name = (source_id or "dataset").replace("/", "-")
    return f"{name}-{tag}.hdf5"


def _same(a: Path, b: Path) -> bool:
    try:
        return a.exists() and b.exists() and os.path.samefile(a, b)
    except OSError:
        return False


def run(args: argparse.Namespace) -> int:
    from offshift.data import io
    from offshift.relabel import relabel

    check_shift_args(args.shift, args.scale, args.terminal_mode, args.gamma)
    if args.terminal_mode == "plain" and args.gamma is not None and not (0.0 < args.gamma < 1.0):
        raise ConfigError(f"--gamma must be in (0, 1), got {args.gamma}")

    src = io.resolve(args.source)
    tag = shift_tag(args.shift, args.scale, args.terminal_mode, args.gamma)
    fmt = args.format
    if args.out is None:
        # a card's shipped file lives in the repository: the default copy goes to the Minari root instead
        fmt = fmt or ("minari" if src.kind == "card-shipped" else src.format)
        dest = derived_dest(src.dataset_id, src.path, fmt, tag)
    else:
        dest = args.out
    fmt = io.dest_format(dest, fmt)
    if fmt == "d4rl" and args.data_format is not None:
        raise ConfigError(f"--data-format picks a Minari backend; DEST '{dest}' is a D4RL .hdf5 file")
    target = io.dest_path(dest, fmt)

    if src.path is not None and (_same(src.path, target) or src.path.resolve() == target.resolve()):
        raise ConfigError(f"DEST '{dest}' is the source itself; relabel writes a new dataset, choose another DEST")
    if src.kind == "remote" and fmt == "minari" and dest == src.dataset_id:
        raise ConfigError(f"DEST '{dest}' is the source itself; relabel writes a new dataset, choose another DEST")
    if target.exists() and not args.force:
        raise DatasetError(f"{target}: DEST already exists (pass --force to replace it)")
    if fmt == "d4rl":
        _check_writable(target)

    data = io.load(args.source, allow_nonfinite=args.allow_nonfinite)
    if len(data) == 0:
        raise DatasetError(f"{src.path or args.source}: has no transitions; nothing to relabel")
    check_reshift(data.meta, shifting=True, allow=args.allow_reshift, where=str(src.path or args.source))
    new = relabel(data, shift=args.shift, scale=args.scale, terminal_mode=args.terminal_mode, gamma=args.gamma)
    if fmt == "minari":
        attrs = dict(new.meta.attrs)
        mm = dict(attrs.get("minari_metadata") or {})
        what = f"rewards relabeled by offshift to {_equation(args.scale, args.shift)}"
        what += f" ({args.terminal_mode}" + (f", gamma={args.gamma:g})" if args.gamma is not None else ")")
        mm["description"] = f"{mm['description'].rstrip('. ')}; {what}" if mm.get("description") else what
        attrs["minari_metadata"] = mm
        new = new.replace(meta=new.meta.replace(dataset_id=dest, attrs=attrs))
        backend = args.data_format or _source_backend(src) or "hdf5"
        written = io.save(new, dest, format="minari", force=args.force, data_format=backend)
    else:
        new = new.replace(meta=new.meta.replace(dataset_id=None))
        written = io.save(new, dest, format="d4rl", force=args.force)

    r0, r1 = new.rewards, data.rewards
    mode = args.terminal_mode + (f", gamma={args.gamma:g}" if args.gamma is not None else "")
    print(
        f"wrote {written} ({fmt}{'/' + backend if fmt == 'minari' else ''}): {len(new)} transitions, "
        f"{new.num_episodes} episodes; rewards {_equation(args.scale, args.shift)} ({mode}); "
        f"reward range [{_f(r1.min())}, {_f(r1.max())}] -> "
        f"[{_f(r0.min())}, {_f(r0.max())}]; checksum {new.checksum()}"
    )
    return 0


def _equation(scale: float, shift: float) -> str:
    """``2*r - 0.5``: the relabel as users read it (multiply first)."""
    return f"{scale:g}*r {'+' if shift >= 0 else '-'} {abs(shift):g}"


def _f(x: float) -> str:
    return f"{float(x):.4g}"


def _source_backend(src: Resolved) -> str | None:
    import json

    from offshift.data.minari_io import data_path_of

    if src.path is None or src.format != "minari":
        return None
    dp = data_path_of(src.path)
    if dp is None:
        return None
    try:
        fmt = json.loads((dp / "metadata.json").read_text()).get("data_format", "hdf5")
    except (OSError, ValueError):
        return None
    return fmt if fmt in ("hdf5", "arrow") else None


def _check_writable(target: Path) -> None:
    """Fail before any work if DEST's folder cannot hold a new file."""
    parent = target.parent
    probe = parent
    while not probe.exists():
        probe = probe.parent
    if not probe.is_dir():
        raise DatasetError(f"{target}: cannot write DEST ({probe} is not a folder)")
    if not os.access(probe, os.W_OK | os.X_OK):
        raise DatasetError(f"{target}: cannot write DEST (no write permission in {probe})")
