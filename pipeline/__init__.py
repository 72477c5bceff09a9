"""Monitoring pipeline: reads recordings (twin or field), runs perception, scores against truth."""
