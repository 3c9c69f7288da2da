"""Ingest: probe and stream-decode videos, images and image folders."""
