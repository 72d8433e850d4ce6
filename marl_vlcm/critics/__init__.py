"""Centralized critics: each reads declared tensordict keys and writes ``("agents", "state_value")``."""
