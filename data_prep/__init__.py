"""Offline converters that write training and evaluation shards."""
