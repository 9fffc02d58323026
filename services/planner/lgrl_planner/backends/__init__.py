"""Planner backends behind one small interface."""
