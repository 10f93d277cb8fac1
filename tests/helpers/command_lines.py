"""Runs a command line of the library in the test process, as `cli.run` does in its own."""

from absl import flags

from nocsformer_jax import cli


def run(module, *args) -> int:
  """`module`'s exit status for the command-line arguments `args` (flags and the rest).

  The flags are defined on a FlagValues of their own: the process's `flags.FLAGS` stays
  untouched, so tools whose flags share names run one after the other.
  """
  flag_values = flags.FlagValues()
  defined = module.define_flags(flag_values)
  try:
    argv = cli.parse_flags([module.__name__, *map(str, args)], flag_values)
  except SystemExit as e:
    return e.code
  return cli.call_main(module.main, argv, defined)
