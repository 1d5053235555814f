"""Offline scoring: replay a bag, predict candidate plans, compare and rank them, write a report."""
