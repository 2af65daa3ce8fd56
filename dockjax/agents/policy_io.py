from dockjax.policy import PolicyFileError, load_policy, save_policy  # noqa: F401
from dockjax.policy import act as actor_apply  # noqa: F401
