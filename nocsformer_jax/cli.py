"""What the command lines share: absl flags, and a mistake on the command line in one line.

Each command line defines its flags in a `define_flags(flag_values=flags.FLAGS)` that returns
their holders (a `types.SimpleNamespace`), called only when the module runs as a program, so
importing it (tests, other tools) defines nothing that could clash; its `main(argv, defined)`
gets the arguments left after the flags (`argv[0]` the program):

    if __name__ == "__main__":
      cli.run(main, define_flags)

A mistake at the command line -- a flag value that does not parse or validate, a required flag
left out, an unknown flag, an argument the program does not take (`main` raises
`app.UsageError`) -- ends in one line on stderr, `error: ...`, and exit status 2, instead of
absl's usage text and status 1. `--help` is absl's: the program's docstring and its flags. The
terminal shows warnings and errors of the libraries underneath (absl, Orbax, TFDS) unless
`--verbosity` asks for more; the programs print their own results.

Imports absl only: a program's `--help` stays fast.
"""

import functools
import sys
import types
from typing import Callable, Sequence

from absl import app
from absl import flags
from absl import logging

USAGE_ERROR_STATUS = 2  # argparse's, and the library's for bad input.


def usage_error(message) -> int:
  """Prints `error: MESSAGE` as one line on stderr; returns the exit status, 2."""
  print("error: " + " ".join(str(message).split()), file=sys.stderr)
  return USAGE_ERROR_STATUS


def parse_flags(argv: Sequence[str], flag_values: flags.FlagValues = flags.FLAGS) -> list[str]:
  """Parses `argv` (program name first) into `flag_values`; returns the arguments left.

  A flag mistake exits with `usage_error`'s line and status 2.
  """
  try:
    return flag_values(list(argv))
  except flags.Error as e:
    sys.exit(usage_error(e))


def parse_config_flags(argv: Sequence[str], config_flag,
                       flag_values: flags.FlagValues = flags.FLAGS) -> list[str]:
  """`parse_flags` for a program with an ml_collections `DEFINE_config_file` flag
  (`config_flag`, its holder): a config file that cannot be loaded, an unknown variant and a
  `--config.FIELD=` override of a field that does not exist (with ml_collections' "Did you
  mean" hint) also end in one line and exit status 2."""
  try:
    remaining = flag_values(list(argv))
    config_flag.value.keys()  # A config file that cannot be read raises only when accessed.
  except flags.Error as e:
    lines = [line.strip() for line in str(e).splitlines() if line.strip()]
    head = lines[0].removeprefix("flag ")
    if len(lines) > 1:  # A config file's own error, with its traceback: the exception's line.
      head = head.split(": Error whilst parsing config file")[0].removesuffix(":")
      head += ": " + lines[-1].split(": ", 1)[-1]
    sys.exit(usage_error(head))
  except (AttributeError, KeyError) as e:  # `--config.FIELD=...` for a field that does not exist.
    missing = e
    while missing is not None and not isinstance(missing, KeyError):
      missing = missing.__context__
    if missing is None or not missing.args:
      raise
    key, _, hint = str(missing.args[0]).partition("\n")  # ml_collections: "'key'\nDid you mean".
    overrides = [arg.split("=", 1)[0] for arg in argv if arg.startswith("--config.")]
    named = [arg for arg in overrides if key.strip("'") in arg.split(".")] or ["--config"]
    sys.exit(usage_error(f"{named[0]}: the config has no field {key}. {hint}".strip()))
  except OSError as e:
    config = next((arg for arg in argv if arg.startswith("--config=")), "--config")
    sys.exit(usage_error(f"{config}: {str(e).strip().splitlines()[-1].strip()}"))
  return remaining


def call_main(main: Callable, argv: Sequence[str], defined: types.SimpleNamespace) -> int:
  """`main(argv, defined)`'s exit status (None counts as 0); an `app.UsageError` becomes
  `usage_error`'s line and status 2."""
  try:
    return main(list(argv), defined) or 0
  except app.UsageError as e:
    return usage_error(e)


def values(defined: types.SimpleNamespace) -> types.SimpleNamespace:
  """The parsed values of `define_flags`' holders, by flag name (a namespace the program may
  amend, e.g. with the settings a `--quick` flag implies)."""
  return types.SimpleNamespace(**{name: holder.value for name, holder in vars(defined).items()})


def no_arguments(argv: Sequence[str]) -> None:
  """Raises `app.UsageError` when arguments other than flags are left in `argv`."""
  if len(argv) > 1:
    raise app.UsageError(f"unexpected arguments {list(argv[1:])}; the program takes flags only")


def one_argument(argv: Sequence[str], usage: str) -> str:
  """The one argument left in `argv` after the flags; else `app.UsageError("give one USAGE")`
  (e.g. `usage="WORKDIR: the run's --workdir"`)."""
  if len(argv) != 2:
    raise app.UsageError(f"give one {usage}")
  return argv[1]


def _parse_program_flags(argv: Sequence[str]) -> list[str]:
  argv = parse_flags(argv, flags.FLAGS)
  if flags.FLAGS["verbosity"].using_default_value:
    flags.FLAGS.verbosity = logging.WARNING  # The libraries' INFO lines only on request.
  return argv


def run(main: Callable, define_flags: Callable[[], types.SimpleNamespace]) -> None:
  """Defines the program's flags, parses the command line and exits with `main`'s status
  (`absl.app.run`, with mistakes reported in one line: module docstring)."""
  defined = define_flags()
  app.run(functools.partial(call_main, main, defined=defined),
          flags_parser=_parse_program_flags)
