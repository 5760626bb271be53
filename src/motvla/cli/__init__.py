"""The ``motvla`` command: one typed command surface.

``motvla fit|validate|test|predict --config stages/<stage>.yaml`` runs LightningCLI (jsonargparse, with
omegaconf interpolation); the stage modules' and data modules' typed ``__init__`` signatures are the schema
and ``--print_config`` shows a run's whole configuration. Every other command is a typed function
(:mod:`motvla.cli.commands`, :mod:`motvla.cli.data`, ...) exposed through jsonargparse the same way:
``--config``, ``--print_config``, help and defaults on every argument, and one grammar
(:mod:`motvla.cli.grammar`: ``-`` or ``_`` spellings, space-separated lists, bare booleans, the renamed options
of earlier versions).

A mistake a user can make (a bad path, a corrupt or wrong-stage checkpoint, a missing renderer or extra, a
bad value) raises one of motvla's own errors (:mod:`motvla.core.errors`), which prints as one line
``motvla <command>: error: ...`` with the fix and exits 2 (``MOTVLA_DEBUG=1`` shows the traceback instead);
any other exception is a bug and keeps its traceback. Nothing heavy is imported to print ``--help``.

May import: every motvla package (it is the top of the layout). Must never be imported by any of them.
"""

from __future__ import annotations

import os
import sys
from pathlib import Path

from motvla.core.errors import MotvlaError

LIGHTNING_SUBCOMMANDS = ("fit", "validate", "test", "predict")

BENIGN_WARNINGS = (
    # Lightning, once per loader: the shard streams define __len__ as the epoch length they were given
    # (samples_per_epoch), and each worker reads its own shards, so the length is exact
    r".*IterableDataset.*has `__len__` defined.*",
    # numpy, on importing torch's / scipy's float info on some CPUs: the subnormals it reports are never used here
    r".*The value of the smallest subnormal for <class 'numpy.float.*'> type is zero.*",
)
"""Third-party warnings that say nothing about a motvla run (each says why); the CLI filters them so that what
is left is worth reading. ``MOTVLA_ALL_WARNINGS=1`` shows them."""


def quiet_benign_warnings() -> None:
    import warnings

    if os.environ.get("MOTVLA_ALL_WARNINGS"):
        return
    for message in BENIGN_WARNINGS:
        warnings.filterwarnings("ignore", message=message)


def commands_map() -> dict:
    """name -> (function, required arguments positional?) or a nested group ``{name: ..., "_help": str}``."""
    from motvla.cli import chat as ch
    from motvla.cli import commands as c
    from motvla.cli import data as d
    from motvla.cli import deploy as dep
    from motvla.cli import evaluate as ev
    from motvla.cli import experiments as ex

    data = {
        "procedural": (d.procedural, False),
        "llava": (d.llava, False),
        "maniskill": (d.maniskill, False),
        "scenes": (d.scenes, False),
        "default": (d.default, False),
        "stats": (d.stats, True),
        "cache-features": (d.cache_features, False),
        "lerobot": (d.lerobot, False),
        "to-lerobot": (d.to_lerobot, False),
        "inspect": (d.inspect, True),
        "_help": "build or inspect webdataset shard sets (see docs/data_format.md)",
    }
    return {
        "evaluate": (ev.evaluate, True),
        "ablate": (ex.ablate, False),
        "table": (ex.table, False),
        "demo": (c.demo, False),
        "reason": (c.reason, True),
        "doctor": (c.doctor, False),
        "export": (c.export, False),
        "plan": (c.plan, False),
        "serve": (dep.serve, False),
        "chat": (ch.chat, False),
        "act": (dep.act, False),
        "bench": (dep.bench, False),
        "data": data,
    }


def _first_line(fn) -> str:
    return (fn.__doc__ or "").strip().splitlines()[0]


OWN_CONFIG = {"plan"}
"""Commands whose ``--config`` is one of their own arguments (``plan``: the stage file and fragments, repeatable
as ``motvla fit``'s) rather than a YAML file of their arguments."""


def _add(sub, name: str, spec, path: str = "") -> None:
    from jsonargparse import ActionConfigFile, ArgumentParser

    from motvla.cli import grammar

    command = f"{path} {name}".strip()
    if isinstance(spec, dict):
        p = ArgumentParser(description=spec["_help"])
        sub.add_subcommand(name, p, help=spec["_help"])  # jsonargparse wants the levels added in order
        inner = p.add_subcommands(dest="kind")
        for k, v in spec.items():
            if k != "_help":
                _add(inner, k, v, command)
        return
    fn, positional = spec
    p = ArgumentParser(description=(fn.__doc__ or "").split("\n\n")[0].strip(), exit_on_error=False)
    if command not in OWN_CONFIG:
        p.add_argument("--config", action=ActionConfigFile, help="a YAML file of this command's arguments")
    p.add_function_arguments(fn, as_positional=positional)
    grammar.apply(p, command)
    sub.add_subcommand(name, p, help=_first_line(fn))


def parser(specs: dict | None = None):
    """The parser of every motvla command but LightningCLI's fit / validate / test / predict (which builds its
    own from the stage file's classes)."""
    from jsonargparse import ArgumentParser

    p = ArgumentParser(
        prog="motvla",
        description="MoTVLA: train, evaluate and deploy. Training and held-out scoring: motvla "
        + "|".join(LIGHTNING_SUBCOMMANDS)
        + " --config stages/<stage>.yaml (LightningCLI; `motvla fit --help`).",
        exit_on_error=False,
    )
    sub = p.add_subcommands(dest="command")
    for name in LIGHTNING_SUBCOMMANDS:
        sub.add_subcommand(
            name, ArgumentParser(add_help=False), help=f"LightningCLI {name} (see `motvla {name} --help`)"
        )
    for name, spec in (specs or commands_map()).items():
        _add(sub, name, spec)
    return p


def lightning_cli(args: list[str] | None) -> None:
    """LightningCLI over any LightningModule / LightningDataModule named by ``class_path`` in the YAML."""
    from lightning.pytorch import LightningDataModule, LightningModule
    from lightning.pytorch.cli import LightningCLI, SaveConfigCallback

    class SaveAndLogConfig(SaveConfigCallback):
        """Writes the resolved config next to the run (LightningCLI's own) and logs it to the logger (W&B)."""

        def save_config(self, trainer, pl_module, stage: str) -> None:
            if trainer.logger is not None:
                trainer.logger.log_hyperparams({"config": self.config.as_dict()})

    class MotvlaCLI(LightningCLI):
        def _parse_ckpt_path(self) -> None:
            """Keeps the command line's model arguments on resume. LightningCLI would replace them with the
            checkpoint's (silently, and swapping the module class for another stage's checkpoint); the stage
            modules compare the two instead and refuse what differs (:mod:`motvla.train.resume`)."""

        def before_instantiate_classes(self) -> None:
            """A ``${...}`` left after parsing (a command-line value: only YAML files are interpolated) is refused,
            naming the key, before anything is built from it (it used to become a folder of that name)."""
            from motvla.cli.config_checks import check_unresolved

            config = self.config[self.subcommand] if self.subcommand else self.config
            check_unresolved(config.as_dict())
            self._cpu_precision(config)

        def _instantiate_trainer(self, config, callbacks):
            """The step-counted progress bar (:class:`motvla.train.callbacks.progress.StepProgressBar`) in place of
            Lightning's default, unless the bar is off or a stage file names one."""
            from lightning.pytorch.callbacks import ProgressBar

            from motvla.train.callbacks.progress import StepProgressBar

            given = config.get("callbacks") or []
            given = given if isinstance(given, list) else [given]
            if config.get("enable_progress_bar", True) is not False and not any(
                isinstance(c, ProgressBar) for c in [*given, *callbacks]
            ):
                callbacks = [*callbacks, StepProgressBar()]
            return super()._instantiate_trainer(config, callbacks)

        def _cpu_precision(self, config) -> None:
            """bf16 autocast on a CPU without native bf16 is 10-40x slower than fp32 for a stage-1 step: such a
            run trains in 32-true instead, said in a warning (``MOTVLA_KEEP_PRECISION=1`` keeps the file's)."""
            import warnings

            from motvla.cli.config_checks import cpu_precision

            trainer = config.get("trainer")
            if trainer is None or os.environ.get("MOTVLA_KEEP_PRECISION"):
                return
            new = cpu_precision(dict(trainer))
            if new is not None:
                warnings.warn(
                    f"trainer.precision={trainer['precision']} runs bf16 matmuls, which this CPU does not have "
                    f"natively (no AVX512-BF16 / AMX / BF16 flag; 48x slower than fp32 where measured): training "
                    f"in {new} instead. MOTVLA_KEEP_PRECISION=1 keeps the configured precision.",
                    stacklevel=2,
                )
                trainer["precision"] = new

    MotvlaCLI(
        LightningModule,
        LightningDataModule,
        subclass_mode_model=True,
        subclass_mode_data=True,
        parser_kwargs={"parser_mode": "omegaconf"},
        save_config_callback=SaveAndLogConfig,
        save_config_kwargs={"overwrite": True},
        args=args,
        auto_configure_optimizers=False,
    )


def _ckpt_arg(argv: list[str]) -> str | None:
    for i, a in enumerate(argv):
        if a.startswith("--ckpt_path="):
            return a.split("=", 1)[1]
        if a == "--ckpt_path" and i + 1 < len(argv):
            return argv[i + 1]
    return None


def _command_name(argv: list[str], specs: dict) -> str:
    """The command as typed, for messages: ``evaluate``, ``data stats``, or ``""`` before any command."""
    if not argv or argv[0] not in specs:
        return argv[0] if argv and not argv[0].startswith("-") else ""
    spec = specs[argv[0]]
    if isinstance(spec, dict) and len(argv) > 1 and argv[1] in spec and argv[1] != "_help":
        return f"{argv[0]} {argv[1]}"
    return argv[0]


def _fail(command: str, message: str) -> None:
    print(f"motvla {command}: error: {message}", file=sys.stderr)
    raise SystemExit(2)


def _run_lightning(argv: list[str], explicit: bool) -> None:
    ckpt = _ckpt_arg(argv)
    if ckpt and ckpt not in ("last", "best", "hpc", "registry") and not ckpt.startswith("registry:"):
        # LightningCLI reads the checkpoint's hyper-parameters itself, before any checkpoint IO of ours: look at
        # the file first, so that a missing or corrupt one is named instead of failing deep inside torch.
        from motvla.inference.checkpoints import check_checkpoint_file, check_sharded_checkpoint

        try:
            if Path(ckpt).is_dir():  # DeepSpeed / FSDP2 write a directory
                check_sharded_checkpoint(ckpt)
            else:
                check_checkpoint_file(ckpt)
        except MotvlaError as e:
            if os.environ.get("MOTVLA_DEBUG"):
                raise
            _fail(argv[0], str(e))
    from lightning.pytorch.utilities.exceptions import SIGTERMException

    try:
        # From the console LightningCLI reads sys.argv itself (passing both makes it warn).
        lightning_cli(argv if explicit else None)
    except SIGTERMException:
        # Lightning's SIGTERM exception is a SystemExit with code 0: a stopped run must not read as a finished one
        print(f"motvla {argv[0]}: stopped by SIGTERM (the line above says what was saved)", file=sys.stderr)
        raise SystemExit(128 + 15) from None
    except Exception as e:
        from omegaconf.errors import OmegaConfBaseException

        if isinstance(e, OmegaConfBaseException):
            # An interpolation that cannot be resolved: say which, not a traceback from deep in omegaconf.
            _fail(argv[0], f"in the configuration: {e}")
        if isinstance(e, MotvlaError) and not os.environ.get("MOTVLA_DEBUG"):
            # A refused checkpoint or resume, bad data, a non-finite loss: one line naming it and the fix.
            _fail(argv[0], f"{e}".strip().replace("\n", " "))
        raise


def _call(ns, name: str, spec) -> None:
    """Calls the command ``name`` with its parsed arguments (a nested group recurses)."""
    if isinstance(spec, dict):
        kind = ns[name]["kind"]
        return _call(ns[name], kind, spec[kind])
    fn, _ = spec
    drop = ("__path__",) if name in OWN_CONFIG else ("config", "__path__")
    args = {k: v for k, v in ns[name].items() if k not in drop}
    return fn(**args)


def main(argv: list[str] | None = None) -> None:
    """``motvla``: LightningCLI for fit / validate / test / predict, the typed command map for the rest. A
    :class:`motvla.core.errors.MotvlaError` (what a user can cause and fix) prints as one line and exits 2;
    anything else is a bug and keeps its traceback."""
    explicit = argv is not None
    quiet_benign_warnings()
    argv = list(sys.argv[1:] if argv is None else argv)
    if argv and argv[0] in LIGHTNING_SUBCOMMANDS:
        import torch

        # Denormal floats (they appear in optimiser / EMA state after some hundred steps) make CPU matmuls
        # several times slower; flush them to zero first thing, before torch starts its intra-op thread pool.
        torch.set_flush_denormal(True)
        _run_lightning(argv, explicit)
        return
    from jsonargparse import ArgumentError

    specs = commands_map()
    command = _command_name(argv, specs)
    p = parser(specs)
    try:
        ns = p.parse_args(argv)
    except ArgumentError as e:
        msg = " ".join(str(e).split())
        known = command.split(" ")[0] in specs
        _fail(command, f"{msg} (see `motvla {command + ' ' if known else ''}--help`)")
    if ns.get("command") is None:
        p.print_help()
        raise SystemExit(2)
    try:
        _call(ns, ns.command, specs[ns.command])
    except MotvlaError as e:
        if os.environ.get("MOTVLA_DEBUG"):
            raise
        _fail(command, f"{e}".strip().replace("\n", " "))


if __name__ == "__main__":
    main()
