"""API schemas (pydantic). These are not tables: see ``app.db.models`` for those."""
