"""Offroad multi-robot navigation on a procedurally generated traversability map."""
