"""marl-vlcm: MAPPO with a swappable centralized critic, including a vision-language critic (MA-VLCM)."""

__version__ = "0.1.0"
