"""Paper tables and figures: evaluations that read ground truth (``labels.jsonl``), which the
reasoning itself must never see."""
