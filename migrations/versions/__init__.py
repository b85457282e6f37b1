"""Alembic revisions (a package only so that the wheel carries them; Alembic skips this file)."""
