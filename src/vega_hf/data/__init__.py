"""Data: the shared example schema, the rule-based instruction annotator, NAVSIM reading and builders."""
