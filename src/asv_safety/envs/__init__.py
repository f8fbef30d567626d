"""Optional gymnasium environments (``pip install 'asv_safety[gym]'``).

``ChannelEnv`` is a scenario's channel as a :class:`gymnasium.Env`: thrust in, state and
flow estimate out, the hull clearance and the constraint violation in ``info``, and a
``shielded=True`` option that passes every action through :func:`asv_safety.shield`.
Registered as ``"asv_safety/Channel-v0"``::

    import gymnasium
    import asv_safety.envs

    env = gymnasium.make("asv_safety/Channel-v0", scenario="configs/paper.toml", shielded=True)
"""

try:
    import gymnasium as _gymnasium
except ImportError as exc:  # pragma: no cover - depends on the extra
    raise ImportError("asv_safety.envs needs gymnasium: pip install 'asv_safety[gym]'") from exc

from .channel import ChannelEnv

__all__ = ["ChannelEnv"]

if "asv_safety/Channel-v0" not in _gymnasium.registry:
    _gymnasium.register(id="asv_safety/Channel-v0", entry_point="asv_safety.envs.channel:ChannelEnv")
