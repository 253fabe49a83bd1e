"""The manipulation world: a WidowX on a Bridge-like table, its objects, layouts, tasks and expert."""
