from dockjax.data.transitions import (  # noqa: F401
    Transitions,
    check,
    critic_inputs,
    discounted_returns,
    make,
    normalize,
    sample,
)
