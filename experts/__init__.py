"""Scripted experts and on-device dataset generation."""
