"""The package's structure: no import cycles, no borrowed private names, modules of a readable size.

The import graph is read from the source with `ast` (imports inside
functions included), so a cycle hidden behind a function-level import fails
here even though Python would only meet it at run time.
"""

import ast
import os

import pytest

PACKAGE = os.path.join(os.path.dirname(os.path.dirname(os.path.abspath(__file__))), 'gesture_jax')
MAX_LINES = 600


def _modules() -> dict[str, str]:
  """{'gesture_jax.pose.hands': path} for every module of the package."""
  out = {}
  root = os.path.dirname(PACKAGE)
  for folder, _, names in os.walk(PACKAGE):
    for name in names:
      if name.endswith('.py'):
        path = os.path.join(folder, name)
        rel = os.path.relpath(path, root)[:-3].replace(os.sep, '.')
        out[rel[:-len('.__init__')] if rel.endswith('.__init__') else rel] = path
  return out


MODULES = _modules()


def _imports(name: str, path: str) -> set[str]:
  """gesture_jax modules that `name` imports (a `from a import b` of a module counts as a.b)."""
  with open(path) as f:
    tree = ast.parse(f.read(), path)
  is_package = path.endswith('__init__.py')
  out = set()
  for node in ast.walk(tree):
    if isinstance(node, ast.Import):
      out.update(a.name for a in node.names if a.name.startswith('gesture_jax'))
    elif isinstance(node, ast.ImportFrom):
      if node.level:
        base = name.split('.')
        base = base[:len(base) - node.level + (1 if is_package else 0)]
        module = '.'.join(base + ([node.module] if node.module else []))
      else:
        module = node.module or ''
      if not module.startswith('gesture_jax'):
        continue
      for alias in node.names:
        sub = f'{module}.{alias.name}'
        out.add(sub if sub in MODULES else module)
  out.discard(name)
  return {m for m in out if m in MODULES}


GRAPH = {name: _imports(name, path) for name, path in MODULES.items()}


def _cycles(graph):
  """Strongly connected components with more than one module (Tarjan)."""
  index, low, stack, on_stack, out = {}, {}, [], set(), []

  def visit(v):
    index[v] = low[v] = len(index)
    stack.append(v)
    on_stack.add(v)
    for w in graph[v]:
      if w not in index:
        visit(w)
        low[v] = min(low[v], low[w])
      elif w in on_stack:
        low[v] = min(low[v], index[w])
    if low[v] == index[v]:
      component = []
      while True:
        w = stack.pop()
        on_stack.discard(w)
        component.append(w)
        if w == v:
          break
      if len(component) > 1:
        out.append(sorted(component))

  for v in sorted(graph):
    if v not in index:
      visit(v)
  return out


def test_cycle_detector_finds_a_planted_cycle():
  graph = {'a': {'b'}, 'b': {'c'}, 'c': {'a'}, 'd': {'a'}, 'e': set()}
  assert _cycles(graph) == [['a', 'b', 'c']]
  assert _cycles({'a': {'b'}, 'b': set()}) == []


def test_import_graph_is_read_from_function_level_imports_too():
  # tasks.depth_estimators imports gesture_jax.inference inside a function.
  assert 'gesture_jax.inference' in GRAPH['gesture_jax.tasks.depth_estimators']
  assert 'gesture_jax.pose.skeleton' in GRAPH['gesture_jax.pose.hands'] or \
      'gesture_jax.pose.skeleton' in GRAPH['gesture_jax.pose.focus']


def test_no_import_cycles_inside_the_package():
  assert _cycles(GRAPH) == []


def test_command_modules_never_import_the_cli_package():
  for name, deps in GRAPH.items():
    if name.startswith('gesture_jax.cli.'):
      assert 'gesture_jax.cli' not in deps, name


def test_the_library_never_imports_tasks_or_cli():
  for name, deps in GRAPH.items():
    if name.startswith(('gesture_jax.tasks', 'gesture_jax.cli', 'gesture_jax.configs')):
      continue
    bad = {d for d in deps if d.startswith(('gesture_jax.tasks', 'gesture_jax.cli'))}
    assert not bad, f'{name} imports {sorted(bad)}'


def _private_uses(path: str) -> list[str]:
  """Private names (``_x``) of other gesture_jax modules that ``path`` uses."""
  with open(path) as f:
    tree = ast.parse(f.read(), path)
  aliases, out = set(), []
  for node in ast.walk(tree):
    if isinstance(node, ast.ImportFrom) and (node.module or '').startswith('gesture_jax'):
      out += [
          f'{node.module}.{a.name}' for a in node.names
          if a.name.startswith('_') and not a.name.startswith('__')
      ]
      aliases.update(a.asname or a.name for a in node.names)
    elif isinstance(node, ast.Import):
      aliases.update((a.asname or a.name).split('.')[0]
                     for a in node.names
                     if a.name.startswith('gesture_jax'))
  for node in ast.walk(tree):
    if (isinstance(node, ast.Attribute) and node.attr.startswith('_') and
        not node.attr.startswith('__') and isinstance(node.value, ast.Name) and
        node.value.id in aliases):
      out.append(f'{node.value.id}.{node.attr}')
  return out


@pytest.mark.parametrize('name', sorted(MODULES))
def test_no_private_names_borrowed_across_modules(name):
  assert _private_uses(MODULES[name]) == []


@pytest.mark.parametrize('name', sorted(MODULES))
def test_modules_are_at_most_600_lines_unless_they_say_why(name):
  path = MODULES[name]
  with open(path) as f:
    text = f.read()
  lines = text.count('\n')
  if lines > MAX_LINES:
    doc = ast.get_docstring(ast.parse(text)) or ''
    assert 'Why one module' in doc, f'{path}: {lines} lines and no "Why one module" paragraph'
