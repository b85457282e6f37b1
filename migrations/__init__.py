"""Alembic migrations, shipped in the wheel as a package so that `beamtune db upgrade` finds them from a
non-editable install (the Docker image) as from a checkout: service/db/migrate.py looks beside `service`."""
