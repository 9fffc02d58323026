"""LGRL planner service."""
