"""SQL storage: typed models, engines and migrations."""
