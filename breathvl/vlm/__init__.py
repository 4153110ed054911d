"""The semantic module as a vision-language model trained here."""
