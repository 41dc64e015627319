"""Figures and reports (the only package that imports matplotlib, with the Agg backend)."""
