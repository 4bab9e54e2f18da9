"""Built-in scenario TOML files (`visform scenarios` lists them)."""
