"""A stand-in for the one piece of FSRL that OSRL's algorithms import: its no-op logger.

FSRL is not on the package index; OSRL's trainers only call ``logger.store(**stats)``."""
