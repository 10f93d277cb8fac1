"""The package's import graph: no cycles, and intra-package imports at the top of the file.

Read from the source (`ast`), function-local imports included, so a cycle hidden by a
late import fails here too.
"""

import ast
import pathlib

PACKAGE = pathlib.Path(__file__).resolve().parents[1] / "nocsformer_jax"

# Modules whose library imports wait inside functions on purpose: command lines that answer
# `--help` without loading JAX / TensorFlow, and the predictor API they use. Being entry
# points, nothing below imports them, so their late imports cannot hide a cycle.
LATE_IMPORTS_ALLOWED = ("nocsformer_jax.main", "nocsformer_jax.predict",
                        "nocsformer_jax.inference", "nocsformer_jax.tools.")


# SPEC §8: the project modules a package may import directly (its own included). Each
# allowed set is closed under these rules, so they also hold for what is imported through.
_GEOMETRY = ("nocsformer_jax.geometry",)
_DATA = _GEOMETRY + ("nocsformer_jax.data",)
_EVALUATION = _DATA + ("nocsformer_jax.evaluation",)
ALLOWED_IMPORTS = {
    "nocsformer_jax.geometry": _GEOMETRY,
    "nocsformer_jax.data": _DATA,
    # Scoring predictions never builds or loads a model.
    "nocsformer_jax.evaluation": _EVALUATION,
    # The evaluators read the datasets and the model's non-learned parts, never a Flax model.
    "nocsformer_jax.evaluators": _EVALUATION + (
        "nocsformer_jax.evaluators", "nocsformer_jax.outputs", "nocsformer_jax.visualization",
        "nocsformer_jax.input_pipeline", "nocsformer_jax.models.baselines",
        "nocsformer_jax.models.localization"),
}
# Modules that must not reach these, directly or through others: reading a checkpoint
# builds no model and no optimizer.
FORBIDDEN_REACH = {
    "nocsformer_jax.checkpointing": ("nocsformer_jax.models", "nocsformer_jax.optim",
                                     "nocsformer_jax.train_state"),
}


def module_name(path: pathlib.Path) -> str:
  parts = path.relative_to(PACKAGE.parent).with_suffix("").parts
  return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def package_imports(path: pathlib.Path, known: set[str]) -> list[tuple[str, bool]]:
  """`(imported module, at top level)` for every `nocsformer_jax` import in `path`."""
  tree = ast.parse(path.read_text())
  name = module_name(path)
  package = name if path.name == "__init__.py" else name.rpartition(".")[0]
  top = {id(node) for node in tree.body}
  found = []
  for node in ast.walk(tree):
    targets = []
    if isinstance(node, ast.Import):
      targets = [alias.name for alias in node.names]
    elif isinstance(node, ast.ImportFrom):
      base = node.module or ""
      if node.level:
        anchor = package.split(".")[:len(package.split(".")) - node.level + 1]
        base = ".".join(anchor + ([node.module] if node.module else []))
      # `from pkg import module` imports the module; `from module import name` the module.
      targets = [f"{base}.{alias.name}" if f"{base}.{alias.name}" in known else base
                 for alias in node.names]
    for target in targets:
      if target.startswith("nocsformer_jax") and target in known and target != name:
        found.append((target, id(node) in top))
  return found


def import_graph() -> tuple[dict[str, set[str]], dict[str, list[str]]]:
  """`({module: imported modules}, {module: modules it imports inside a function})`."""
  paths = {module_name(p): p for p in PACKAGE.rglob("*.py")}
  known = set(paths)
  graph, late = {}, {}
  for name, path in paths.items():
    imports = package_imports(path, known)
    graph[name] = {target for target, _ in imports}
    late[name] = sorted({target for target, at_top in imports if not at_top})
  return graph, late


def find_cycle(graph: dict[str, set[str]]) -> list[str] | None:
  """One cycle `[a, b, ..., a]` of `graph`, or None (iterative depth-first search)."""
  state = {}  # 1: on the current path, 2: finished.
  for root in sorted(graph):
    if root in state:
      continue
    path, stack = [root], [iter(sorted(graph[root]))]
    state[root] = 1
    while stack:
      nxt = next(stack[-1], None)
      if nxt is None:
        state[path.pop()] = 2
        stack.pop()
      elif state.get(nxt) == 1:
        return path[path.index(nxt):] + [nxt]
      elif nxt not in state:
        state[nxt] = 1
        path.append(nxt)
        stack.append(iter(sorted(graph[nxt])))
  return None


def test_find_cycle_finds_a_planted_cycle():
  assert find_cycle({"a": {"b"}, "b": {"c"}, "c": set()}) is None
  assert find_cycle({"a": {"b"}, "b": {"c"}, "c": {"a"}, "d": {"a"}}) == ["a", "b", "c", "a"]
  assert find_cycle({"a": {"a"}}) == ["a", "a"]


def test_package_has_no_import_cycle():
  graph, _ = import_graph()
  assert len(graph) > 50  # The walk saw the package.
  assert "nocsformer_jax.models.trunk" in graph["nocsformer_jax.models.nocsformer"]
  cycle = find_cycle(graph)
  assert cycle is None, "import cycle: " + " -> ".join(cycle)


def test_late_package_imports_only_in_entry_points():
  _, late = import_graph()
  offenders = {name: targets for name, targets in late.items()
               if targets and not name.startswith(LATE_IMPORTS_ALLOWED)}
  assert not offenders, f"function-local nocsformer_jax imports (move them to the top): {offenders}"


def test_the_library_never_imports_the_dataset_builders():
  # SPEC §8: runs read prepared datasets by name and build them with the `tfds` command line.
  graph, _ = import_graph()
  assert "nocsformer_jax.tfds.omninocs.omninocs_dataset_builder" in graph  # The walk saw it.
  importers = {name: sorted(t for t in targets if t.startswith("nocsformer_jax.tfds"))
               for name, targets in graph.items() if not name.startswith("nocsformer_jax.tfds")}
  offenders = {name: targets for name, targets in importers.items() if targets}
  assert not offenders, f"library modules that import a dataset builder: {offenders}"


def reachable(graph: dict[str, set[str]], module: str) -> set[str]:
  """Every module `module` imports, directly or through others."""
  seen, todo = set(), [module]
  while todo:
    for nxt in graph[todo.pop()]:
      if nxt not in seen:
        seen.add(nxt)
        todo.append(nxt)
  return seen


def _in(module: str, prefixes) -> bool:
  return any(module == p or module.startswith(p + ".") for p in prefixes)


def test_packages_import_only_their_layers():
  graph, _ = import_graph()
  offenders = {}
  for package, allowed in ALLOWED_IMPORTS.items():
    members = [m for m in graph if _in(m, (package,))]
    assert members, package  # The rule names a package that exists.
    for module in members:
      bad = sorted(t for t in graph[module] if not _in(t, allowed))
      if bad:
        offenders[module] = bad
  assert not offenders, f"imports across SPEC §8's layers: {offenders}"


def test_modules_do_not_reach_what_they_must_not_build():
  graph, _ = import_graph()
  for module, forbidden in FORBIDDEN_REACH.items():
    reached = sorted(m for m in reachable(graph, module) if _in(m, forbidden))
    assert not reached, f"{module} imports {reached}"


def test_the_layer_checks_catch_planted_imports():
  graph = {"nocsformer_jax.checkpointing": {"nocsformer_jax.sharding"},
           "nocsformer_jax.sharding": {"nocsformer_jax.optim"}, "nocsformer_jax.optim": set()}
  assert reachable(graph, "nocsformer_jax.checkpointing") == {"nocsformer_jax.sharding",
                                                               "nocsformer_jax.optim"}
  assert _in("nocsformer_jax.models.registry", ("nocsformer_jax.models",))
  assert not _in("nocsformer_jax.models_extra", ("nocsformer_jax.models",))
