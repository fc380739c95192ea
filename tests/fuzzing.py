"""What the file fuzz tests share: the values a person (or a broken generator) might put anywhere
in a file, and mutations of a parsed file's tree."""

import copy

from hypothesis import strategies as st

SCALARS = st.one_of(
    st.floats(allow_nan=True, allow_infinity=True),
    st.sampled_from([0.0, -0.0, -1.0, 1e-12, 1e-300, -1e-300, 1e300, -1e300, float("nan"), float("inf"),
                     -float("inf"), 0.1, 2.5, 100.0]),
    st.integers(min_value=-(2**63), max_value=2**63 - 1),
    st.sampled_from([0, 1, -1, 2, 3, 2**31, 2**63 - 1, -(2**63)]),
    st.booleans(),
    st.text(max_size=12),
    st.sampled_from(["../../x", "", " ", "a/b", "/etc/passwd", "~/x", "scenarios/urban.toml", "urban", "highway",
                     "parking", "tour", "TSEMO-A-VDP", "rti-gn-qrqp", "dtlz2", "straight", "arc", "curve", "J1"]),
)
VALUES = st.recursive(SCALARS, lambda inner: st.lists(inner, max_size=4) | st.dictionaries(st.text(max_size=6),
                                                                                            inner, max_size=3),
                      max_leaves=6)


def paths(node, prefix=()):
    """Every key path in a nested dict/list structure."""
    out = []
    if isinstance(node, dict):
        for k, v in node.items():
            out.append((*prefix, k))
            out += paths(v, (*prefix, k))
    elif isinstance(node, list):
        for i, v in enumerate(node):
            out.append((*prefix, i))
            out += paths(v, (*prefix, i))
    return out


def mutate(data, base: dict, max_changes: int = 3) -> dict:
    """A copy of ``base`` with 1..max_changes places replaced, deleted or added (drawn from ``data``)."""
    doc = copy.deepcopy(base)
    for _ in range(data.draw(st.integers(1, max_changes))):
        where = paths(doc)
        if not where:
            break
        path = data.draw(st.sampled_from(where))
        parent = doc
        for key in path[:-1]:
            parent = parent[key]
        action = data.draw(st.sampled_from(["replace", "replace", "replace", "delete", "add"]))
        if action == "replace":
            parent[path[-1]] = data.draw(VALUES)
        elif action == "delete":
            del parent[path[-1]]
        elif isinstance(parent, dict):
            parent[data.draw(st.text(min_size=1, max_size=8))] = data.draw(VALUES)
    return doc
