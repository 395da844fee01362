"""``vp3d phantom``: show, export a CTA, import your own anatomy, generate variants."""

from __future__ import annotations

import argparse
from pathlib import Path

from vp3d.errors import InputError
from vp3d.phantoms import Phantom

DEFAULT = "default"


def resolve_phantom(spec: str) -> Phantom:
    """``default`` (the embedded five-task phantom), ``variant:SEED`` (a procedural variant:
    its parameters drawn by ``random_params`` from SEED, as ``phantom generate`` does) or a
    phantom folder."""
    from vp3d.phantoms import default_phantom, load_phantom

    if spec == DEFAULT:
        return default_phantom()
    if spec.startswith(VARIANT):
        return _variant(spec)
    return load_phantom(spec)


VARIANT = "variant:"


def _variant(spec: str) -> Phantom:
    import numpy as np

    from vp3d.phantoms.anatomy import random_params
    from vp3d.phantoms.default import generate_phantom

    try:
        seed = int(spec[len(VARIANT):])
    except ValueError:
        raise InputError(f"expected variant:SEED with an integer seed, got {spec!r}",
                         field="--phantom") from None
    return generate_phantom(random_params(np.random.default_rng(seed)), seed)


def _parse_entry(text: str | None) -> str | list[float] | None:
    if text is None or "," not in text:
        return text
    try:
        point = [float(x) for x in text.split(",")]
    except ValueError:
        raise InputError(f"expected NAME or x,y,z in mm, got {text!r}", field="--entry") from None
    if len(point) != 3:
        raise InputError(f"expected three numbers x,y,z, got {text!r}", field="--entry")
    return point


def _show(args: argparse.Namespace) -> int:
    from vp3d.phantoms.figure import save_phantom_figure

    if Path(args.out).suffix.lower() != ".png":
        raise InputError("must end in .png", field="--out")
    phantom = resolve_phantom(args.phantom)
    out = save_phantom_figure(phantom, args.out)
    print(f"{phantom.name}: {len(phantom.tree)} nodes, {phantom.tree.n_branches} branches, "
          f"{len(phantom.tasks)} tasks -> {out}")
    return 0


def _export_cta(args: argparse.Namespace) -> int:
    out = Path(args.out)
    if not (out.name.endswith(".nii.gz") or out.name.endswith(".nii")):
        raise InputError("must end in .nii.gz or .nii", field="--out")
    if args.spacing_mm <= 0:
        raise InputError(f"must be positive, got {args.spacing_mm}", field="--spacing-mm")
    from vp3d.phantoms.cta import CtaParams, synthetic_cta, write_cta

    phantom = resolve_phantom(args.phantom)
    volume, affine = synthetic_cta(phantom.tree, CtaParams(spacing_mm=args.spacing_mm),
                                   seed=args.seed)
    write_cta(out, volume, affine)
    print(f"{phantom.name}: CTA {volume.shape} voxels at {args.spacing_mm} mm -> {out}")
    return 0


def _import(args: argparse.Namespace) -> int:
    from vp3d.phantoms import save_phantom
    from vp3d.phantoms.importer import import_phantom

    report = import_phantom(args.mesh, args.centerlines or [], entry=_parse_entry(args.entry),
                            name=args.name)
    out = save_phantom(report.phantom, args.out)
    for note in report.notes:
        print(note)
    print(f"{report.phantom.name} -> {out}")
    return 0


def _generate(args: argparse.Namespace) -> int:
    import numpy as np

    from vp3d.phantoms import AnatomyParams, generate_phantom, random_params, save_phantom

    if args.arch_type is None:
        params = random_params(np.random.default_rng(args.seed))
    else:
        params = AnatomyParams(arch_type=args.arch_type)
    phantom = generate_phantom(params, seed=args.seed)
    out = save_phantom(phantom, args.out, with_lumen=not args.no_lumen)
    print(f"{phantom.name} ({params}) -> {out}")
    return 0


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("phantom", help="show, export, import or generate phantoms")
    ps = p.add_subparsers(dest="action", metavar="ACTION")
    ps.required = True

    show = ps.add_parser("show", help="PNG of the tree in 3D and in every task view")
    show.add_argument("--phantom", default=DEFAULT, help="phantom folder, or 'default'")
    show.add_argument("--out", required=True, help="output .png")
    show.set_defaults(run=_show)

    cta = ps.add_parser("export-cta", help="synthetic CTA volume (NIfTI) of a phantom")
    cta.add_argument("--phantom", default=DEFAULT, help="phantom folder, or 'default'")
    cta.add_argument("--out", required=True, help="output .nii.gz")
    cta.add_argument("--spacing-mm", type=float, default=0.8, help="voxel size (default 0.8)")
    cta.add_argument("--seed", type=int, default=0, help="noise seed")
    cta.set_defaults(run=_export_cta)

    imp = ps.add_parser("import", help="phantom folder from a mesh and 3D Slicer centerlines")
    imp.add_argument("--mesh", required=True, help="lumen mesh (.stl/.obj/.ply)")
    imp.add_argument("--centerlines", nargs="+", help="3D Slicer curve markups (.mrk.json)")
    imp.add_argument("--entry", help="curve end NAME[:start|:end] or point x,y,z (mm)")
    imp.add_argument("--name", help="phantom name (default: the mesh's file name)")
    imp.add_argument("--out", required=True, help="output phantom folder (must not exist)")
    imp.set_defaults(run=_import)

    gen = ps.add_parser("generate", help="a seeded procedural variant as a phantom folder")
    gen.add_argument("--seed", type=int, required=True)
    gen.add_argument("--arch-type", choices=["I", "II", "III", "bovine"],
                     help="fix the arch type (default: drawn with the rest from the seed)")
    gen.add_argument("--no-lumen", action="store_true", help="skip writing lumen.stl")
    gen.add_argument("--out", required=True, help="output phantom folder (must not exist)")
    gen.set_defaults(run=_generate)
