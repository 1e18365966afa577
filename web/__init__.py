"""Static front end served by the service: the live job dashboard (``/dashboard/``)."""

from pathlib import Path

ROOT = Path(__file__).resolve().parent
