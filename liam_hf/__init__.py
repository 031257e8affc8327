"""liam-hf: LIAM for ALFRED as a Hugging Face model package."""
