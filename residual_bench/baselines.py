"""Entry points of the built-in baseline submissions (``agents/baselines/*``).

Each attribute is a representation factory ``factory(env_info, **kwargs)``
for one built-in representation, referenced from its submission manifest as
``entry_point = "residual_bench.baselines:<name>"``.
"""

from residual_bench.features.representations import BUILTINS, make_representation


def _factory(name):
    def factory(info, **kwargs):
        return make_representation(name, info, **kwargs)
    factory.__name__ = name
    factory.__qualname__ = name
    return factory


for _name in BUILTINS:
    globals()[_name] = _factory(_name)

__all__ = list(BUILTINS)
