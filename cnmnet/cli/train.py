"""``cnmnet train [CONFIG] -o RUN_DIR [flags]``: train CNMNet in the paper's three stages."""

from __future__ import annotations

from pathlib import Path

import click

from cnmnet.config import PRESETS, STAGES, apply_overrides, load_config, preset
from cnmnet.train import CONFIG_NAME, LAST_CHECKPOINT, TrainingInterrupted, train
from cnmprep.cli.options import CONTEXT_SETTINGS, overwrite, parse_size
from cnmprep.errors import CnmprepError
from cnmprep.locking import OutputLock

__all__ = ["command", "FLAG_SETTINGS"]

# convenience flags -> the setting they override
FLAG_SETTINGS = {
    "train_windows": "data.train_windows", "val_windows": "data.val_windows", "stage": "train.stage",
    "max_steps": "train.max_steps", "batch_size": "train.batch_size", "width": "model.width",
    "device": "train.device", "workers": "data.num_workers", "lr": "optim.lr", "seed": "train.seed",
    "sources": "data.num_sources", "verify": "data.verify",
}


@click.command("train", context_settings=CONTEXT_SETTINGS)
@click.argument("config_file", required=False, type=click.Path(exists=True, dir_okay=False))
@click.option("-o", "--output", "output", type=click.Path(file_okay=False), default=None,
              help="Run folder (train.run_dir): config.yaml, log.jsonl, last.pt, <stage>.pt.")
@click.option("--preset", "preset_name", type=click.Choice(list(PRESETS)), default=None,
              help="Start from a named preset instead of a config file (paper, release, demo, learn).")
@click.option("--train-windows", "--windows", "train_windows", type=click.Path(exists=True, dir_okay=False),
              help="Windows file to train on.")
@click.option("--val-windows", type=click.Path(exists=True, dir_okay=False), help="Windows file to validate on.")
@click.option("--stage", type=click.Choice([*STAGES, "all"]), help="Stage(s) to train (default all).")
@click.option("--epochs", type=click.IntRange(min=0), help="Epochs of every stage (paper 6).")
@click.option("--max-steps", "--steps", "max_steps", type=click.IntRange(min=0),
              help="At most this many steps per stage (0 = no cap).")
@click.option("--batch-size", type=click.IntRange(min=1))
@click.option("--width", type=float, help="Model channel multiplier (1.0 = the release).")
@click.option("--size", "size", default=None, help="Network input WxH (multiples of 32), e.g. 256x192.")
@click.option("--sources", type=click.Choice(["2", "4", "6"]), help="Source views per window.")
@click.option("--lr", type=float, help="Adam learning rate (paper 1e-4).")
@click.option("--seed", type=int)
@click.option("--device", help="auto, cpu, cuda or cuda:N.")
@click.option("--workers", type=click.IntRange(min=0), help="DataLoader worker processes.")
@click.option("--verify", is_flag=True, default=None,
              help="Check each shard's sha256 against the manifest.json of its folder first (data.verify).")
@click.option("--set", "settings", multiple=True, metavar="SECTION.FIELD=VALUE",
              help="Override any setting, e.g. --set loss.form=release (repeatable).")
@click.option("--resume/--no-resume", default=None,
              help="Continue the run in the folder (default: resume when it holds a checkpoint).")
@overwrite
@click.option("--quiet", is_flag=True, help="No progress bar.")
def command(config_file: str | None, preset_name: str | None, output: str | None, settings: tuple[str, ...],
            epochs: int | None, size: str | None, resume: bool | None, overwrite: bool, quiet: bool, **flags) -> None:
    """Train on the windows of a config file (YAML or TOML, every setting; see docs/training.md).

    Flags override the file. Re-running into the same run folder resumes from its last checkpoint with the
    saved config (plus any flags given); --overwrite starts again.
    """
    if config_file is not None and preset_name is not None:
        raise click.UsageError("give a CONFIG_FILE or --preset, not both")
    try:
        overrides = [f"{FLAG_SETTINGS[k]}={v}" for k, v in flags.items() if v is not None]
        if epochs is not None:
            overrides += [f"train.epochs_{s}={epochs}" for s in STAGES]
        if size is not None:
            parsed = parse_size(size)
            if parsed is None:
                raise click.BadParameter("expected WxH", param_hint="--size")
            overrides += [f"data.width={parsed[0]}", f"data.height={parsed[1]}"]
        if quiet:
            overrides.append("train.progress=false")
        overrides += list(settings)
        if output is not None:
            overrides.append(f"train.run_dir={output}")
        base = preset(preset_name) if preset_name else load_config(config_file)
        run_dir = Path(apply_overrides(base, overrides).train.run_dir)
        has_checkpoint = (run_dir / LAST_CHECKPOINT).exists()
        if resume is None:
            resume = has_checkpoint and not overwrite
        if resume and not has_checkpoint:
            raise click.ClickException(f"{run_dir}: nothing to resume (no {LAST_CHECKPOINT})")
        if resume and config_file is None and preset_name is None and (run_dir / CONFIG_NAME).exists():
            base = load_config(run_dir / CONFIG_NAME)
        config = apply_overrides(base, overrides)
        click.get_current_context().with_resource(OutputLock(run_dir, "cnmnet train"))  # one writer per run
        if resume:
            click.echo(f"resuming {run_dir} from {LAST_CHECKPOINT}")
        run_dir = train(config, resume=resume, overwrite=overwrite and not resume)
    except TrainingInterrupted as exc:
        raise click.ClickException(str(exc)) from exc
    except CnmprepError as exc:
        raise click.ClickException(str(exc)) from exc
    click.echo(f"done: {run_dir} (checkpoints {', '.join(p.name for p in sorted(run_dir.glob('*.pt')))})")
