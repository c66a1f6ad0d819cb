"""Wire schemas (pydantic v2): unknown fields forbidden, NaN/inf rejected, units in the field names."""
