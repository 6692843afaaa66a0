# Prompts of the two-stage VLM instruction annotator (vega_hf.data.vlm_annotate), after the paper's
# "Instruction Annotation" paragraph. Every output line records `version`; change it whenever a prompt
# or a generation setting below changes, so annotations made with different prompts can be told apart.
#
# Placeholders: {num_history} {num_future} {frame_rate} {future_seconds}, and in stage 2 {scene}
# {behaviour} {hints}. Images are inserted before the text of the turn that shows them.
version: vlm_v1
system: >-
  You are an expert driving instructor who describes traffic scenes precisely and briefly.
stage1_scene: >-
  These are {num_history} consecutive front-camera frames of a car, taken at {frame_rate} Hz, oldest first;
  the last one is the current moment. Describe the scene: the road layout, the traffic participants
  (vehicles, pedestrians, cyclists) with where they are and what they are doing, and the static objects
  that matter for driving (traffic lights and their state, signs, cones, barriers, parked cars).
stage1_behaviour: >-
  These are the next {num_future} front-camera frames of the same car ({future_seconds} s at {frame_rate} Hz).
  Describe how the car drives over this time: its speed changes, turns and lane changes, and how it
  interacts with the traffic participants you described (yielding, following, overtaking, stopping for them).
  Measured motion, which is more reliable than what the images suggest: {hints}.
stage2_instruction: >-
  Scene: {scene}

  Driving behaviour: {behaviour}

  Measured motion: {hints}.

  Write one concise driving instruction (at most 20 words) that a passenger could give the driver of the
  current frame so that the driver does exactly this. Use the imperative, mention the relevant traffic
  participants or landmarks when they explain the manoeuvre, and do not mention frames, cameras or images.
  Answer with the instruction only.
generation:
  stage1_max_new_tokens: 256
  stage2_max_new_tokens: 48
  do_sample: false
