"""rode: RODE (Wang et al., ICLR 2021) role-based multi-agent RL."""

from importlib.metadata import PackageNotFoundError, version

try:
    __version__ = version("rode")  # pyproject.toml is the one place the number is written
except PackageNotFoundError:  # a source tree on sys.path without `pip install -e .`
    __version__ = "0+unknown"


def _register_envs() -> None:
    """Make ``pettingzoo.make("parallel", "skirmish/<map>-v0")`` work after ``import rode``.

    Costs numpy + pettingzoo imports only (entry points are strings, loaded on ``make``).
    """
    try:
        from rode.envs.skirmish import register_pettingzoo
    except ImportError:  # a partial install without numpy/pettingzoo still imports
        return
    register_pettingzoo()


_register_envs()
