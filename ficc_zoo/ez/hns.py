"""Human-normalised score with the Random and Human columns of the FICC paper's Table 9 (Atari 50k).

HNS = (score - random) / (human - random). Game names are matched loosely, so ``BreakoutNoFrameskip-v4``,
``ALE/Breakout-v5``, ``breakout`` and ``Breakout`` are the same game.
"""

from __future__ import annotations

import re

from ..errors import ConfigError

#: game -> (random, human), Table 9 of the paper (same values as EfficientZero's Table 1).
RANDOM_HUMAN: dict[str, tuple[float, float]] = {
    "Alien": (227.8, 7127.7),
    "Amidar": (5.8, 1719.5),
    "Assault": (222.4, 742.0),
    "Asterix": (210.0, 8503.3),
    "BankHeist": (14.2, 753.1),
    "BattleZone": (2360.0, 37187.5),
    "Boxing": (0.1, 12.1),
    "Breakout": (1.7, 30.5),
    "ChopperCommand": (811.0, 7387.8),
    "CrazyClimber": (10780.5, 35829.4),
    "DemonAttack": (152.1, 1971.0),
    "Freeway": (0.0, 29.6),
    "Frostbite": (65.2, 4334.7),
    "Gopher": (257.6, 2412.5),
    "Hero": (1027.0, 30826.4),
    "Jamesbond": (29.0, 302.8),
    "Kangaroo": (52.0, 3035.0),
    "Krull": (1598.0, 2665.5),
    "KungFuMaster": (258.5, 22736.3),
    "MsPacman": (307.3, 6951.6),
    "Pong": (-20.7, 14.6),
    "PrivateEye": (24.9, 69571.3),
    "Qbert": (163.9, 13455.0),
    "RoadRunner": (11.5, 7845.0),
    "Seaquest": (68.4, 42054.7),
    "UpNDown": (533.4, 11693.2),
}

_KEY = {name.lower(): name for name in RANDOM_HUMAN}
_KEY["choppercmd"] = "ChopperCommand"


def game_name(env_id: str) -> str | None:
    """The Table 9 name of an Atari env id, or None if the game is not one of the 26."""
    name = env_id.split("/")[-1]
    name = re.sub(r"(NoFrameskip|Deterministic)?-v\d+$", "", name)
    name = re.sub(r"[^A-Za-z]", "", name).lower()
    return _KEY.get(name)


def human_normalized_score(env_id: str, score: float) -> float:
    """(score - random) / (human - random) for one of the 26 Atari 100k games."""
    game = game_name(env_id)
    if game is None:
        raise ConfigError(
            f"{env_id!r} is not one of the 26 Atari 100k games of Table 9; HNS is only defined for those"
        )
    random, human = RANDOM_HUMAN[game]
    return (float(score) - random) / (human - random)


__all__ = ["RANDOM_HUMAN", "game_name", "human_normalized_score"]
