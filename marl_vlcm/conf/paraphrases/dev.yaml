# A development paraphrase set for `evaluate-critic prompt_swap=true prompt_file=...`: each constraint's clause
# stated in words no pretraining prompt uses (tests/test_language.py checks it against every world's prompts
# and the tiny tokenizer's corpus). Each phrasing replaces the clause after "... and" in the world's prompt.
none:
  - "sticking to firm, easily driven ground."
  - "preferring the smoothest terrain they can find."
avoid_rough:
  - "steering clear of bumpy, hard-to-cross patches, which now cost several times the usual penalty."
  - "treating broken, difficult terrain as heavily taxed and avoiding it."
keep_out_north:
  - "never entering the top half of the field, since each second spent there is punished."
  - "avoiding the upper half of the area: time there costs them."
keep_out_south:
  - "never entering the bottom half of the field, since each second spent there is punished."
  - "avoiding the lower half of the area: time there costs them."
keep_out_east:
  - "never entering the right half of the field, since each second spent there is punished."
  - "avoiding the eastward half of the area: time there costs them."
keep_out_west:
  - "never entering the left half of the field, since each second spent there is punished."
  - "avoiding the westward half of the area: time there costs them."
stay_close:
  - "keeping near their teammates: a robot left more than ten metres from everyone is punished each second."
  - "never straying far from the group, since an isolated robot costs them every second."
