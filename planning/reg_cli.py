"""`auscultate register SCAN.ply [--side front|back] [--sex male|female] [--height M] [--json]`.

Registers a point-cloud file; ``--sex`` and ``--height`` (when the record gives them) select references of
the patient's sex and stature (:func:`auscultate.planning.body_model.patient_references`).

Prints the landmarks (name, x, y, z in the scan's frame), the fitness and the verdict; with ``--json`` one
object ``{"landmarks": {name: [x, y, z]}, "fitness", "residual_m", "verdict", "reasons", "reference",
"seconds"}``. Bad input gives a one-line error on stderr and exit code 2.
"""

from __future__ import annotations

import json
import math
import sys
import time
from pathlib import Path

import typer

from auscultate.planning.point_cloud import read_point_cloud
from auscultate.planning.reg_common import RegistrationInputError
from auscultate.planning.registration import register


def register_command(
    scan: Path = typer.Argument(..., help="point cloud file (.ply, .pcd, .xyz), metres, any rigid frame"),
    side: str = typer.Option("front", "--side", help="which side of the body the camera saw: front or back"),
    json_out: bool = typer.Option(False, "--json", help="print one JSON object instead of a table"),
    sex: str | None = typer.Option(None, "--sex", help="the patient's sex if known: male or female"),
    height: float | None = typer.Option(
        None, "--height", help="the patient's standing height in metres if known (1.2-2.3)"
    ),
) -> None:
    """Register the reference body models onto SCAN and print the auscultation landmarks."""
    if side not in ("front", "back"):
        print(f"error: --side must be 'front' or 'back', got {side!r}", file=sys.stderr)
        raise typer.Exit(2)
    if sex not in (None, "male", "female"):
        print(f"error: --sex must be 'male' or 'female', got {sex!r}", file=sys.stderr)
        raise typer.Exit(2)
    if height is not None and not (math.isfinite(height) and 1.2 <= height <= 2.3):
        print(f"error: --height {height}: give the standing height in metres, 1.2-2.3", file=sys.stderr)
        raise typer.Exit(2)
    t0 = time.perf_counter()
    try:
        points, normals = read_point_cloud(Path(scan))
        res = register(
            points,
            normals,
            side,  # type: ignore[arg-type]
            patient_sex=sex,  # type: ignore[arg-type]
            patient_height_m=height,
        )
    except RegistrationInputError as exc:
        print(f"error: {exc}", file=sys.stderr)
        raise typer.Exit(2) from None
    seconds = time.perf_counter() - t0
    if json_out:
        doc = {
            "landmarks": {k: [float(c) for c in v] for k, v in res.landmarks.items()},
            "fitness": res.fitness,
            "residual_m": res.residual_m,
            "verdict": res.verdict,
            "reasons": list(res.reasons),
            "reference": res.reference,
            "seconds": seconds,
        }
        print(json.dumps(doc))
        return
    from rich.console import Console
    from rich.table import Table

    table = Table(title=f"{scan} ({side})")
    for col in ("landmark", "x (m)", "y (m)", "z (m)"):
        table.add_column(col)
    for k, v in res.landmarks.items():
        table.add_row(k, f"{v[0]:.4f}", f"{v[1]:.4f}", f"{v[2]:.4f}")
    con = Console()
    con.print(table)
    con.print(
        f"fitness {res.fitness:.3f}  residual {res.residual_m * 1000:.1f} mm  reference {res.reference}  "
        f"verdict [bold]{res.verdict}[/bold]  ({seconds:.2f} s)"
    )
    for r in res.reasons:
        con.print(f"  - {r}")


def main() -> None:
    """Stand-alone entry point (the lead mounts :func:`register_command` in the ``auscultate`` CLI)."""
    typer.run(register_command)


if __name__ == "__main__":
    main()
