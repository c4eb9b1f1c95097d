"""Options shared by several commands, defined once."""

from __future__ import annotations

import re

import click

from cnmprep.limits import MAX_SIZE_PIXELS, MAX_SIZE_SIDE

__all__ = [
    "allow_missing", "check_options", "CONTEXT_SETTINGS", "dataset", "DATASETS", "device", "DEVICES", "every",
    "max_translation", "output_dir", "overwrite", "parse_intrinsics", "parse_size", "pipeline_options", "quiet",
    "scheduler", "size", "small_color", "source_options", "split", "workers",
]

DATASETS = ("auto", "scannet", "7scenes", "sun3d", "tum", "simplerecon")
CONTEXT_SETTINGS = {"help_option_names": ["-h", "--help"]}
"""Context settings of every group and command. Declared on each command too, not only on the groups: click
builds a command's help option once, from the first context it sees, so a command invoked on its own (as the
tests do) would otherwise keep ``--help`` without ``-h`` for every later use in the process."""




def parse_size(value: str) -> tuple[int, int] | None:
    """``"WxH"`` -> (W, H); ``"native"`` -> None. Raises click.BadParameter otherwise, and for sizes above
    :data:`MAX_SIZE_SIDE` per side or :data:`MAX_SIZE_PIXELS` in all (checked before anything is allocated)."""
    if value == "native":
        return None
    m = re.fullmatch(r"(\d{1,9})x(\d{1,9})", value)
    if not m or int(m.group(1)) <= 0 or int(m.group(2)) <= 0:
        raise click.BadParameter(f"expected WxH (e.g. 320x256) or 'native', got {value!r}")
    w, h = int(m.group(1)), int(m.group(2))
    if max(w, h) > MAX_SIZE_SIDE or w * h > MAX_SIZE_PIXELS:
        raise click.BadParameter(f"{w}x{h} is above the limit of {MAX_SIZE_SIDE} pixels per side and "
                                 f"{MAX_SIZE_PIXELS} pixels in all")
    return w, h


def parse_intrinsics(ctx, param, value: str | None) -> tuple[float, float, float, float] | None:
    """``"fx,fy,cx,cy"`` -> four floats (finite, fx and fy > 0); None stays None. click.BadParameter otherwise."""
    if value is None:
        return None
    try:
        values = tuple(float(v) for v in value.split(","))
    except ValueError:
        values = ()
    if len(values) != 4 or not all(v == v and abs(v) != float("inf") for v in values) or min(values[:2]) <= 0:
        raise click.BadParameter(f"expected FX,FY,CX,CY (four finite numbers, FX and FY > 0), got {value!r}")
    return values  # type: ignore[return-value]


def _size_callback(ctx, param, value):
    return parse_size(value)


output_dir = click.option("-o", "--output", "output", required=True, type=click.Path(file_okay=False),
                          help="Output folder (created if missing).")
dataset = click.option("--dataset", type=click.Choice(DATASETS), default="auto", show_default=True,
                       help="Dataset layout of the sources; auto detects it.")
size = click.option("--size", default="native", show_default=True, callback=_size_callback,
                    help="Frame size WxH of the shards, or 'native' (the depth camera's size).")
every = click.option("--every", type=click.IntRange(min=1), default=1, show_default=True,
                     help="Keep every K-th frame of each source sequence.")
split = click.option("--split", "split_file", type=click.Path(exists=True, dir_okay=False), default=None,
                     help="File of scan names (one per line) to restrict dataset roots to.")
overwrite = click.option("--overwrite", is_flag=True, help="Recompute outputs that are already complete.")
workers = click.option("--workers", type=click.IntRange(min=1), default=None,
                       help="Local worker processes (default: one per core); 1 runs in-process.")
scheduler = click.option("--scheduler", default=None, metavar="ADDRESS",
                         help="Use an existing dask cluster, e.g. tcp://host:8786, instead of a local one.")


allow_missing = click.option("--allow-missing", is_flag=True,
                             help="Keep a frame that lacks its colour, depth or pose file, flagged with an invalid "
                                  "pose (black colour, no depth), instead of failing the scan.")
max_translation = click.option("--max-translation", type=click.FloatRange(min=0, min_open=True), default=1000.0,
                               show_default=True, metavar="METRES",
                               help="Flag a pose farther than this from the world origin as invalid.")
small_color = click.option("--small-color", type=click.Choice(["error", "resample"]), default="error",
                           show_default=True,
                           help="Colour smaller than depth: refuse the scan, or upsample it into the depth camera.")


def check_options(f):
    """--allow-missing, --max-translation, --small-color: what the frame checks accept."""
    return allow_missing(max_translation(small_color(f)))


quiet = click.option("-q", "--quiet", is_flag=True,
                     help="Print only errors and the summary (no progress, no per-scan lines).")
DEVICES = ("auto", "cpu", "cuda")
device = click.option("--device", type=click.Choice(DEVICES), default="auto", show_default=True,
                      help="Where the local normals are computed: auto = CUDA when torch sees a GPU, else CPU.")


def pipeline_options(f):
    """--workers and --scheduler, for the commands whose per-scan work runs through dask."""
    return workers(scheduler(f))


def source_options(f):
    """--dataset, --size, --every, --split: how raw sources are read and resized."""
    return dataset(size(every(split(f))))
