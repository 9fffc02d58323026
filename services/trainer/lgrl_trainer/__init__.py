"""LGRL trainer worker."""
