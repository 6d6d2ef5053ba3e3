"""Question answering for clinicians and patients."""
