"""Jobs behind ``marl-vlcm <job>``: each is a config dataclass plus ``run(cfg) -> result``."""
