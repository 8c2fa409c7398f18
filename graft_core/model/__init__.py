"""The GRAFT model: frozen prefix, view anchors, action expert with its two heads, twin critics."""
