"""What every sub-command shares: the Typer apps, error exits and human/JSON output.

Conventions (DESIGN.md "Command line"):
- bad input prints one line ``lowdim: error: ...`` to stderr and exits with status 2;
- every command prints a human table by default, and ``--json`` prints exactly one JSON object
  on stdout (progress bars and notes go to stderr so scripts can parse stdout).
Heavy imports (mujoco, matplotlib) happen inside the commands, so ``lowdim --help`` is quick.
"""

from __future__ import annotations

import json
import math
import signal
from collections.abc import Iterator, Mapping, Sequence
from contextlib import contextmanager
from typing import Any, NoReturn

import typer
from rich.console import Console
from rich.table import Table
from rich.text import Text

from lowdim._text import terminal_safe
from lowdim.params import ParamError

DOCS = "docs/index.md in the repository (the site: `make docs` builds it into site/)"
"""Where the documentation is, as ``lowdim`` with no arguments and ``lowdim --help`` say."""

FIRST_COMMANDS = (
    ("demo", "lowdim demo", "the paper's main effect on HalfCheetah and its report, in minutes"),
    (
        "dim",
        "lowdim dim states.npy",
        "the dimensions of a trajectory (.npy or .csv, a state a row)",
    ),
    (
        "train",
        "lowdim train --env HalfCheetah --post lower-mesh --out runs/hc",
        "train a policy with a dimension post-processor",
    ),
    ("evaluate", "lowdim evaluate runs/hc", "returns, dimensions and failures of a policy"),
    (
        "reproduce",
        "lowdim reproduce --preset smoke --out store",
        "the paper's experiment (train, evaluate, robustness) and its report",
    ),
)
"""The five commands a newcomer needs first: name, an example, what it does."""


def example(command: str, what: str = "") -> str:
    """A command's ``epilog=``: one example, shown last in its ``--help`` (Markdown: the
    command on its own line as code)."""
    return f"**Example**{f' ({what})' if what else ''}:\n\n    {command}"


def guide() -> str:
    """What ``lowdim`` with no arguments prints: the first five commands and the docs."""
    width = max(len(name) for name, _, _ in FIRST_COMMANDS) + 2
    lines = [
        "lowdim trains RL policies whose trajectories have a low fractional dimension,",
        "measures that dimension, and shows what it buys (Gillen & Byl, CoRL 2020).",
        "",
        "Start here:",
    ]
    for name, line, what in FIRST_COMMANDS:
        lines += [f"  {name:<{width}}{what}", f"  {'':<{width}}{line}"]
    lines += [
        "",
        "Every command and option: lowdim --help; one command's: lowdim COMMAND --help.",
        f"Documentation: {DOCS}.",
    ]
    return "\n".join(lines)


app = typer.Typer(
    name="lowdim",
    no_args_is_help=False,  # no arguments: guide() (the callback), not the whole --help
    add_completion=False,
    pretty_exceptions_enable=False,
    # Markdown, not Rich markup: help texts state defaults as "[100]", which Rich markup would
    # take for a style tag and silently drop.
    rich_markup_mode="markdown",
)
bench_app = typer.Typer(
    help="Benchmarks: each times the project's code against a baseline in the same process.",
    no_args_is_help=True,
    epilog=example("lowdim bench meshdim", "the mesh dimension against a per-point dict"),
)
app.add_typer(bench_app, name="bench")


class EpochProgress:
    """Rich progress bar on stderr: epoch, return, post-processed return, dimension, steps/s.
    ``keys``: the metrics row's names of the three (``train``'s by default; ``refine`` logs
    its unperturbed network's)."""

    def __init__(
        self,
        total: int,
        done: int,
        enabled: bool,
        *,
        task: str = "train",
        keys: tuple[str, str, str] = ("return_mean", "post_return_mean", "dim_mean"),
    ) -> None:
        from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn

        self.keys = keys
        self.progress = Progress(
            TextColumn("epoch"),
            MofNCompleteColumn(),
            BarColumn(),
            TextColumn("return {task.fields[ret]}"),
            TextColumn("post {task.fields[post]}"),
            TextColumn("dim {task.fields[dim]}"),
            TextColumn("{task.fields[sps]} steps/s"),
            console=stderr,
            disable=not enabled,
            # No refresh thread: the dimension workers are forked once training starts, and a
            # thread writing to stderr at that moment could leave a worker locked for ever.
            auto_refresh=False,
        )
        self.task = self.progress.add_task(
            task, total=total, completed=done, ret="-", post="-", dim="-", sps="-"
        )

    def __enter__(self) -> EpochProgress:
        self.progress.start()
        return self

    def __exit__(self, *exc: Any) -> None:
        self.progress.stop()

    def __call__(self, state: Any, row: dict[str, Any]) -> None:
        ret, post, dim = self.keys
        self.progress.update(
            self.task,
            completed=state.epoch,
            ret=f"{row[ret]:.1f}",
            post=f"{row[post]:.1f}",
            dim=f"{row[dim]:.2f}",
            sps=f"{row['steps_per_s']:.0f}",
            refresh=True,
        )


def _print_version(value: bool) -> None:
    if value:
        from importlib.metadata import PackageNotFoundError, version

        try:
            typer.echo(f"lowdim {version('lowdim')}")
        except PackageNotFoundError:  # run from a source tree that was never installed
            typer.echo("lowdim (not installed: no version metadata)")
        raise typer.Exit()


@app.callback(
    invoke_without_command=True,
    epilog=f"Documentation: {DOCS}.\n\n" + example("lowdim demo", "the paper's main effect"),
)
def _main(
    ctx: typer.Context,
    show_version: bool = typer.Option(
        False,
        "--version",
        callback=_print_version,
        is_eager=True,
        help="Print the installed version of lowdim and exit.",
    ),
    imports: list[str] = typer.Option(
        [],
        "--import",
        metavar="MODULE",
        show_default=False,
        help="Import this Python module first (repeatable), so that what it registers (a "
        "task, a post-processor, a disturbance) is available to the command, its child "
        "processes and Ray workers: lowdim --import mypkg train --post my-post ...",
    ),
) -> None:
    """Train reinforcement-learning policies whose trajectories have a low fractional
    dimension, measure that dimension, and show what it buys (Gillen & Byl, CoRL 2020)."""
    if ctx.invoked_subcommand is None:
        typer.echo(guide())
        raise typer.Exit()
    if imports:
        from lowdim.plugins import PluginError, import_modules

        try:
            import_modules(imports)
        except PluginError as exc:
            fail(str(exc))


stdout = Console()
stderr = Console(stderr=True)


class UsageError(Exception):
    """Bad input from the user: reported in one line, exit status 2."""


def timed_progress(label: str, enabled: bool) -> Any:
    """A Rich progress display on stderr (:func:`lowdim._progress.timed_progress`)."""
    from lowdim._progress import timed_progress as on_console

    return on_console(label, enabled, stderr)


def one_of(names: Sequence[str]) -> str:
    """``a, b or c``: a registry's names for a help text."""
    names = list(names)
    return names[0] if len(names) == 1 else f"{', '.join(names[:-1])} or {names[-1]}"


def env_help(default: str | None = None, *, gym: bool = False) -> str:
    """``--env``'s help: the task registry's names (:mod:`lowdim.envs.tasks`, at import time),
    then, for a command that takes the general path (``gym``: train, evaluate), ``gym:ID``,
    then ``[default]`` when given."""
    from lowdim.envs.tasks import task_names, v4_task_names

    v4 = v4_task_names()
    v4_text = f"; -v4 for {', '.join(v4)}" if v4 else ""
    gym_text = (
        "; or gym:ID, any Gymnasium environment with 1-D Box spaces (gym:Pendulum-v1; "
        "an id a package registers after lowdim --import PKG)"
        if gym
        else ""
    )
    return (
        f"{one_of(task_names())}, or a task a module registers (lowdim --import MODULE); "
        f"-v5 accepted{v4_text}{gym_text}" + (f" [{default}]." if default else ".")
    )


def option_name(name: str) -> str:
    """The option a command gives library argument ``name`` as: Typer names each option after
    its parameter (``push_rate`` -> ``--push-rate``), and lowdim's commands name theirs after
    the library arguments they pass on."""
    return "--" + name.replace("_", "-")


def fail(
    message: str | Exception, code: int = 2, options: Mapping[str, str] | None = None
) -> NoReturn:
    """Print ``lowdim: error: message`` on one line to stderr and exit with ``code``
    (2: bad input; 1: the work itself failed, e.g. training diverged). Control characters
    from names in the message (a file name with ESC or a newline) are shown escaped.

    A library's :class:`~lowdim.params.ParamError` names its arguments (``push_rate``); here
    each becomes the command's option for it (:func:`option_name`: ``--push-rate``; or as
    ``options`` maps it), so a library function's check is the command's check, not repeated
    in the command."""
    if isinstance(message, ParamError):
        given = options or {}
        message = message.named(lambda name: given.get(name) or option_name(name))
    # whitespace first (a multi-line library message reads as one line), then the controls
    one_line = terminal_safe(" ".join(str(message).split()))
    typer.echo(f"lowdim: error: {one_line}", err=True)
    raise typer.Exit(code=code)


class Signalled(Exception):
    """SIGTERM turned into an exception (SIGINT already is one: KeyboardInterrupt)."""

    def __init__(self, signum: int) -> None:
        super().__init__(signal.Signals(signum).name)
        self.signum = signum


def _raise_signalled(signum: int, frame: Any) -> None:
    raise Signalled(signum)


@contextmanager
def exit_on_signals(note: str) -> Iterator[None]:
    """End the command on SIGINT/SIGTERM with one line ``lowdim: SIGNAME received: note`` and
    status 128 + signal (130, 143), instead of a traceback (SIGINT) or a silent death (SIGTERM).

    Work in flight is abandoned where it stands; lowdim's writes are atomic, so nothing is
    half-written. Outside the main thread (signals cannot be set there) this does nothing.
    """
    try:
        previous = signal.signal(signal.SIGTERM, _raise_signalled)
        # A job started in the background of a non-interactive shell inherits SIGINT ignored,
        # and Python then installs no KeyboardInterrupt handler: `kill -INT` would do nothing.
        # train stops on SIGINT whatever it inherited; so does every command using this.
        previous_int = signal.signal(signal.SIGINT, signal.default_int_handler)
    except ValueError:  # not the main thread
        previous = previous_int = None
    try:
        yield
    except KeyboardInterrupt:
        typer.echo(f"lowdim: SIGINT received: {terminal_safe(note)}", err=True)
        raise typer.Exit(code=128 + signal.SIGINT) from None
    except Signalled as exc:
        typer.echo(f"lowdim: {exc} received: {terminal_safe(note)}", err=True)
        raise typer.Exit(code=128 + exc.signum) from None
    finally:
        if previous is not None:
            signal.signal(signal.SIGTERM, previous)
        if previous_int is not None:
            signal.signal(signal.SIGINT, previous_int)


def _jsonable(value: Any) -> Any:
    if hasattr(value, "tolist"):
        value = value.tolist()
    if isinstance(value, float) and not math.isfinite(value):
        return None if math.isnan(value) else (1e308 if value > 0 else -1e308)
    if isinstance(value, Mapping):
        return {str(k): _jsonable(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [_jsonable(v) for v in value]
    return value


def print_note(message: str) -> None:
    """Print ``lowdim: note: message`` on stderr, control characters from names escaped."""
    typer.echo(f"lowdim: note: {terminal_safe(message)}", err=True)


def emit(result: Mapping[str, Any], as_json: bool, title: str | None = None) -> None:
    """Print ``result`` as one JSON object (``as_json``) or as a two-column Rich table.

    ``title`` and the values are plain text, never Rich markup (a file name in them prints as
    it is, control characters escaped); the table is at least as wide as its title, so a long
    file name in it stays on one line while the terminal is wide enough."""
    if as_json:
        typer.echo(json.dumps(_jsonable(dict(result))))
        return
    heading = Text(terminal_safe(title)) if title is not None else None
    width = min(heading.cell_len + 4, stdout.width) if heading is not None else None
    table = Table(title=heading, show_header=True, header_style="bold", min_width=width)
    table.add_column("quantity")
    table.add_column("value", justify="right")
    for key, value in result.items():
        if isinstance(value, float):
            text = f"{value:.6g}"
        elif isinstance(value, list | tuple) and len(value) > 8:
            text = f"[{len(value)} values]"
        elif isinstance(value, list | tuple):
            text = "[" + ", ".join(f"{v:.6g}" if isinstance(v, float) else str(v) for v in value)
            text += "]"
        else:
            text = str(value)
        # Text, not markup: "[12.1, 25.5]" or a path with brackets must print as it is
        table.add_row(Text(terminal_safe(key)), Text(terminal_safe(text)))
    stdout.print(table)


def _physics_help() -> str:
    from lowdim.envs.physics import physics_help

    return physics_help()


def _device_help() -> str:
    from lowdim.envs.physics import device_help

    return device_help()


PHYSICS_HELP = _physics_help()
"""``--physics``'s help, from the back-end registry (:mod:`lowdim.envs.physics`)."""
DEVICE_HELP = _device_help()


def check_backend(physics: str, device: str, *, key: str = "--physics") -> None:
    """Exit 2 with one line unless ``physics``/``device`` name a registered back end that runs
    on ``device`` and can run here (its packages installed, e.g. the ``lowdim[warp]`` extra).
    ``key``: how the back end was named (``--physics``, or a config's key)."""
    from lowdim.envs.physics import get_physics

    try:
        backend = get_physics(physics)
        backend.check_device(device, key=key)
    except ValueError as exc:
        fail(exc)
    if not backend.available():
        how = backend.install or "install what it needs"
        fail(f"{key} {physics} cannot run here: what it needs is not installed; {how}")
    problem = backend.device_problem(device)
    if problem:
        fail(problem)
