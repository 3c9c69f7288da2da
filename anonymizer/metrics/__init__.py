"""Accuracy metrics of fitted bodies against ground truth."""
