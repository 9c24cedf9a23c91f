# The standard Tier 2 narration vocabulary (collection guide). Annotators narrate each phase
# with one of these sentences, slots filled from the episode (e.g. object: red block). A
# narration outside it is reported in report.json ("out_of_vocabulary"), never dropped.
narrations:
  - reach toward the {object}
  - close gripper on {object}
  - lift {object} to height
  - transport {object} toward {target}
  - lower {object} onto {target}
  - open gripper
# Merging
max_boundary_disagreement_s: 0.3   # annotators further apart than this (mean, s) is a warning
min_text_agreement: 0.8            # fewer reference segments shared by every annotator is a warning
caption_min_confidence: 0.5        # Tier 3 captions below this confidence are not used
