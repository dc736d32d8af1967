"""The package's layers: every import goes inward, and no modules import each other in a cycle.

LAYERS is the one rule table: a module's layer is the first folder under ``formation_control/``
(or ``sim_nodes``), and it may import only the layers listed for it (and its own). Imports are
read with ``ast`` from the source, module level and inside functions alike (a deferred import
is still a dependency), so a new module or layer is checked without editing this test; a layer
missing from the table fails it.

KNOWN_OUTWARD lists the outward imports that exist today, each with the reason it is not yet
moved: the test fails on any other, and on an entry that no longer occurs (so the list only
shrinks).
"""

import ast
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]
PACKAGES = ('formation_control', 'sim_nodes')

# layer: the layers it may import (besides itself). The package root (formation_control/
# __init__.py: SOURCE_ROOT) is below every layer.
LAYERS = {'core': set()}
LAYERS['controllers'] = {'core'}
LAYERS['plants'] = {'core'}
LAYERS['formation'] = {'core', 'controllers', 'plants'}
LAYERS['bag'] = {'core'}
LAYERS['ros'] = {'core', 'controllers', 'bag'}
LAYERS['nodes'] = LAYERS['ros'] | {'ros', 'formation', 'plants'}
LAYERS['sim_nodes'] = LAYERS['nodes']
LAYERS['analysis'] = {'core', 'controllers', 'bag', 'formation', 'plants'}
LAYERS['orchestration'] = LAYERS['nodes'] | {'analysis'}
LAYERS['bench'] = LAYERS['nodes'] | {'analysis', 'sim_nodes'}
LAYERS['cli'] = LAYERS['bench'] | {'bench', 'orchestration', 'nodes'}
ROOT_LAYER = ''

# (importing module, imported module): why it is still there
KNOWN_OUTWARD = {}


def module_name(path):
    """Return the dotted module name of a source file under ROOT."""
    parts = list(path.relative_to(ROOT).with_suffix('').parts)
    if parts[-1] == '__init__':
        parts.pop()
    return '.'.join(parts)


def source_modules():
    """Return {module name: path} of every module of the packages."""
    return {module_name(p): p for package in PACKAGES for p in sorted(
        (ROOT / package).rglob('*.py'))}


def imported_modules(name, path, known):
    """Return the modules of ours (in ``known``) that module ``name`` imports, anywhere in it."""
    is_package = path.name == '__init__.py'
    found = set()
    for node in ast.walk(ast.parse(path.read_text(encoding='utf-8'), str(path))):
        if isinstance(node, ast.Import):
            targets = [alias.name for alias in node.names]
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = name.split('.')[:len(name.split('.')) - node.level + is_package]
                module = '.'.join(base + ([node.module] if node.module else []))
            else:
                module = node.module
            # "from package import module" imports the module; otherwise a name of ``module``
            targets = [f'{module}.{a.name}' if f'{module}.{a.name}' in known else module
                       for a in node.names]
        else:
            continue
        for target in targets:
            while target and target not in known:   # a name inside a module: the module
                target = target.rpartition('.')[0]
            if target and target != name:
                found.add(target)
    return found


def layer_of(module):
    """Return the layer of a module: 'sim_nodes', a formation_control subpackage, or ''."""
    package, _, rest = module.partition('.')
    if package == 'sim_nodes':
        return 'sim_nodes'
    return rest.partition('.')[0]


def import_graph():
    """Return {module: set of our modules it imports}."""
    modules = source_modules()
    return {name: imported_modules(name, path, modules) for name, path in modules.items()}


def outward_imports(graph):
    """Return {(module, imported): (its layer, the imported layer)} of imports LAYERS forbids."""
    bad = {}
    for module, targets in graph.items():
        mine = layer_of(module)
        for target in targets:
            theirs = layer_of(target)
            if theirs in (mine, ROOT_LAYER) or theirs in LAYERS.get(mine, ()):
                continue
            bad[module, target] = (mine, theirs)
    return bad


def cycles(graph):
    """Return the import cycles of ``graph``: its strongly connected components of > 1 module.

    Tarjan's algorithm, iterative (no recursion limit on a long import chain).
    """
    index, low, on_stack, stack, found = {}, {}, set(), [], []
    for start in sorted(graph):
        if start in index:
            continue
        work = [(start, iter(sorted(graph[start])))]
        index[start] = low[start] = len(index)
        stack.append(start)
        on_stack.add(start)
        while work:
            node, children = work[-1]
            for child in children:
                if child not in index:
                    index[child] = low[child] = len(index)
                    stack.append(child)
                    on_stack.add(child)
                    work.append((child, iter(sorted(graph.get(child, ())))))
                    break
                if child in on_stack:
                    low[node] = min(low[node], index[child])
            else:
                work.pop()
                if work:
                    low[work[-1][0]] = min(low[work[-1][0]], low[node])
                if low[node] == index[node]:
                    component = []
                    while True:
                        member = stack.pop()
                        on_stack.discard(member)
                        component.append(member)
                        if member == node:
                            break
                    if len(component) > 1:
                        found.append(sorted(component))
    return found


def test_every_layer_is_in_the_table():
    layers = {layer_of(m) for m in source_modules()} - {ROOT_LAYER}
    assert layers - set(LAYERS) == set(), 'add the new layer to LAYERS with what it may import'
    assert set().union(*LAYERS.values()) <= set(LAYERS)


def test_imports_go_inward():
    bad = outward_imports(import_graph())
    new = {pair: layers for pair, layers in bad.items() if pair not in KNOWN_OUTWARD}
    assert new == {}, 'outward imports (module -> module: layer -> layer):\n' + '\n'.join(
        f'{m} -> {t}: {a} -> {b}' for (m, t), (a, b) in sorted(new.items()))
    gone = set(KNOWN_OUTWARD) - set(bad)
    assert gone == set(), f'no longer imported: remove from KNOWN_OUTWARD: {sorted(gone)}'


def test_no_import_cycle():
    found = cycles(import_graph())
    assert found == [], 'import cycles:\n' + '\n'.join(' <-> '.join(c) for c in found)


# --- the checks themselves, on made-up graphs (so the tests above can fail) -----------------

def test_outward_import_is_reported():
    graph = {'formation_control.core.a': {'formation_control.ros.b'},
             'formation_control.ros.b': {'formation_control.core.a'},
             'formation_control.nodes.c': {'formation_control.ros.b', 'formation_control'}}
    assert outward_imports(graph) == {
        ('formation_control.core.a', 'formation_control.ros.b'): ('core', 'ros')}


def test_cycle_is_reported():
    graph = {'a': {'b'}, 'b': {'c'}, 'c': {'a', 'd'}, 'd': set(), 'e': {'e', 'd'}}
    assert cycles(graph) == [['a', 'b', 'c']]


def test_imports_are_resolved_to_modules(tmp_path):
    package = tmp_path / 'formation_control' / 'core'
    package.mkdir(parents=True)
    (package / '__init__.py').write_text('from .geometry import f\n')
    (package / 'geometry.py').write_text(
        'import math\nfrom formation_control.core import limits\n'
        'def g():\n    from ..core.limits import RobotLimits\n')
    known = {'formation_control.core', 'formation_control.core.geometry',
             'formation_control.core.limits'}
    assert imported_modules('formation_control.core.geometry', package / 'geometry.py',
                            known) == {'formation_control.core.limits'}
    assert imported_modules('formation_control.core', package / '__init__.py', known) == {
        'formation_control.core.geometry'}


@pytest.mark.parametrize('module, layer', [('formation_control', ''),
                                           ('formation_control.bag.cdr', 'bag'),
                                           ('sim_nodes.simulator_node', 'sim_nodes')])
def test_layer_of(module, layer):
    assert layer_of(module) == layer
