"""The docs quote the registry's parameter table verbatim: a parameter changed in the registry
(its default, range, unit or description) and not in docs/sim_node.md fails here."""
import re
from pathlib import Path

from kf_board_ros.model import registry

DOC = Path(__file__).resolve().parents[1] / 'docs' / 'sim_node.md'


def _generated_block(text):
    m = re.search(r'<!-- generated: python -m kf_board_ros\.model\.registry[^>]*-->\n(.*?)'
                  r'<!-- end of generated table -->', text, re.S)
    assert m, 'docs/sim_node.md lost the markers of its generated parameter table'
    return m.group(1)


def test_docs_parameter_table_is_the_registry():
    assert _generated_block(DOC.read_text()) == registry.markdown_table(), (
        'docs/sim_node.md: regenerate its table with python -m kf_board_ros.model.registry')


def test_table_rows_carry_every_registry_fact():
    rows = registry.markdown_table().splitlines()[2:]
    assert len(rows) == len(registry.PARAMETERS)
    by_name = {re.match(r'\| `([^`]+)`', r).group(1): r for r in rows}
    assert list(by_name) == list(registry.model_parameter_names())
    assert '| (0, 1000] |' in by_name['M']                    # open lower bound shown open
    assert '| unset (= mu) |' in by_name['mu_s']
    assert '| exact, small_lambda |' in by_name['kinematics']
    assert by_name['gravity_sign_erratum'].startswith('| `gravity_sign_erratum` | false |  |')
    for p in registry.PARAMETERS:
        assert p.description in by_name[p.name]
