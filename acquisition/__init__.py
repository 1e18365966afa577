"""Captures: manifest format, image I/O, synthetic capture renderer."""
