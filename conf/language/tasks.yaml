# Tier 1 language: the default task catalogue (loaded by tasks.instructions.load_catalogue).
#
# One entry per task the collection stations record. Each task names its family, whether an
# episode must carry an instruction (needs_language), the slots its templates fill, at least
# three instruction templates (ids unique across the whole catalogue, `{slot}` placeholders
# only for declared slots), and which modalities an episode of it must / may record. Modality
# names are those of conf/modalities.yaml; force_torque is required for insertion and wiping.
#
# pick_place_block's templates are what the simulator draws from (tasks/simulate/language.py):
# keep those ids and texts verbatim.
version: 1
tasks:
  # --- pick and place (transport) ------------------------------------------------------
  - id: pick_place_block
    family: pick_place
    needs_language: true
    slots: [object, target]
    templates:
      pick_place/0: "pick up the {object} and place it on the {target}"
      pick_place/1: "put the {object} on the {target}"
      pick_place/2: "move the {object} onto the {target}"
      pick_place/3: "place the {object} on top of the {target}"
    modalities:
      required: [rgb_primary, joint_positions, gripper_width]
      optional: [rgb_wrist, depth_primary, joint_velocities, force_torque]

  - id: place_in_container
    family: pick_place
    needs_language: true
    slots: [object, container]
    templates:
      place_in_container/0: "put the {object} in the {container}"
      place_in_container/1: "pick up the {object} and drop it into the {container}"
      place_in_container/2: "place the {object} inside the {container}"
    modalities:
      required: [rgb_primary, joint_positions, gripper_width]
      optional: [rgb_wrist, depth_primary, joint_velocities, force_torque]

  - id: place_upright
    family: pick_place
    needs_language: true
    slots: [object, target]
    templates:
      place_upright/0: "stand the {object} upright on the {target}"
      place_upright/1: "pick up the {object} and set it upright on the {target}"
      place_upright/2: "place the {object} standing up on the {target}"
    modalities:
      required: [rgb_primary, joint_positions, gripper_width]
      optional: [rgb_wrist, depth_primary, joint_velocities, force_torque]

  - id: stack_block
    family: pick_place
    needs_language: true
    slots: [object, base]
    templates:
      stack_block/0: "stack the {object} on the {base}"
      stack_block/1: "put the {object} on top of the {base}"
      stack_block/2: "place the {object} onto the {base} to make a stack"
    modalities:
      required: [rgb_primary, joint_positions, gripper_width]
      optional: [rgb_wrist, depth_primary, joint_velocities, force_torque]

  # --- sorting -------------------------------------------------------------------------
  - id: sort_by_color
    family: sorting
    needs_language: true
    slots: [color, bin]
    templates:
      sort_by_color/0: "put all the {color} objects in the {bin}"
      sort_by_color/1: "sort the {color} items into the {bin}"
      sort_by_color/2: "move every {color} object to the {bin}"
    modalities:
      required: [rgb_primary, joint_positions, gripper_width]
      optional: [rgb_wrist, depth_primary, joint_velocities]

  - id: sort_into_bins
    family: sorting
    needs_language: true
    slots: [object, bin]
    templates:
      sort_into_bins/0: "sort the {object} into the {bin}"
      sort_into_bins/1: "put the {object} in the {bin} where it belongs"
      sort_into_bins/2: "drop the {object} into the {bin}"
    modalities:
      required: [rgb_primary, joint_positions, gripper_width]
      optional: [rgb_wrist, depth_primary, joint_velocities]

  - id: sort_by_size
    family: sorting
    needs_language: true
    slots: [objects, area]
    templates:
      sort_by_size/0: "line up the {objects} from smallest to largest on the {area}"
      sort_by_size/1: "arrange the {objects} by size on the {area}"
      sort_by_size/2: "order the {objects} on the {area} from small to big"
    modalities:
      required: [rgb_primary, joint_positions, gripper_width]
      optional: [rgb_wrist, depth_primary, joint_velocities]

  # --- tool use ------------------------------------------------------------------------
  - id: sweep_into_dustpan
    family: tool_use
    needs_language: true
    slots: [tool, object, target]
    templates:
      sweep_into_dustpan/0: "use the {tool} to sweep the {object} into the {target}"
      sweep_into_dustpan/1: "sweep the {object} into the {target} with the {tool}"
      sweep_into_dustpan/2: "pick up the {tool} and brush the {object} into the {target}"
    modalities:
      required: [rgb_primary, joint_positions, gripper_width]
      optional: [rgb_wrist, depth_primary, joint_velocities, force_torque]

  - id: pull_with_hook
    family: tool_use
    needs_language: true
    slots: [tool, object]
    templates:
      pull_with_hook/0: "use the {tool} to pull the {object} closer"
      pull_with_hook/1: "grab the {tool} and drag the {object} toward you"
      pull_with_hook/2: "bring the {object} within reach using the {tool}"
    modalities:
      required: [rgb_primary, joint_positions, gripper_width]
      optional: [rgb_wrist, depth_primary, joint_velocities, force_torque]

  - id: scoop_into_container
    family: tool_use
    needs_language: true
    slots: [material, container, tool]
    templates:
      scoop_into_container/0: "scoop the {material} into the {container} with the {tool}"
      scoop_into_container/1: "use the {tool} to scoop {material} into the {container}"
      scoop_into_container/2: "transfer the {material} to the {container} using the {tool}"
    modalities:
      required: [rgb_primary, rgb_wrist, joint_positions, gripper_width]
      optional: [depth_primary, joint_velocities, force_torque]

  # --- articulated objects (drawers, doors, lids) --------------------------------------
  - id: open_drawer
    family: articulated
    needs_language: true
    slots: [drawer]
    templates:
      open_drawer/0: "open the {drawer}"
      open_drawer/1: "pull the {drawer} open"
      open_drawer/2: "slide the {drawer} out"
    modalities:
      required: [rgb_primary, joint_positions, gripper_width]
      optional: [rgb_wrist, depth_primary, joint_velocities, force_torque]

  - id: close_drawer
    family: articulated
    needs_language: false
    slots: [drawer]
    templates:
      close_drawer/0: "close the {drawer}"
      close_drawer/1: "push the {drawer} shut"
      close_drawer/2: "slide the {drawer} closed"
    modalities:
      required: [rgb_primary, joint_positions, gripper_width]
      optional: [rgb_wrist, depth_primary, joint_velocities, force_torque]

  - id: open_door
    family: articulated
    needs_language: true
    slots: [door]
    templates:
      open_door/0: "open the {door}"
      open_door/1: "swing the {door} open"
      open_door/2: "pull the {door} open by its handle"
    modalities:
      required: [rgb_primary, joint_positions, gripper_width]
      optional: [rgb_wrist, depth_primary, joint_velocities, force_torque]

  - id: remove_lid
    family: articulated
    needs_language: true
    slots: [container]
    templates:
      remove_lid/0: "take the lid off the {container}"
      remove_lid/1: "open the {container} by lifting its lid"
      remove_lid/2: "remove the lid from the {container}"
    modalities:
      required: [rgb_primary, joint_positions, gripper_width]
      optional: [rgb_wrist, depth_primary, joint_velocities, force_torque]

  # --- contact rich (wiping, insertion) ------------------------------------------------
  - id: wipe_surface
    family: contact_rich
    needs_language: false
    slots: [surface, tool]
    templates:
      wipe_surface/0: "wipe the {surface} with the {tool}"
      wipe_surface/1: "clean the {surface} using the {tool}"
      wipe_surface/2: "use the {tool} to wipe down the {surface}"
    modalities:
      required: [rgb_primary, joint_positions, gripper_width, force_torque]
      optional: [rgb_wrist, depth_primary, joint_velocities]

  - id: insert_peg
    family: contact_rich
    needs_language: false
    slots: [peg, hole]
    templates:
      insert_peg/0: "insert the {peg} into the {hole}"
      insert_peg/1: "push the {peg} into the {hole}"
      insert_peg/2: "fit the {peg} in the {hole}"
    modalities:
      required: [rgb_primary, joint_positions, gripper_width, force_torque]
      optional: [rgb_wrist, depth_primary, joint_velocities]

  - id: insert_plug
    family: contact_rich
    needs_language: true
    slots: [plug, socket]
    templates:
      insert_plug/0: "plug the {plug} into the {socket}"
      insert_plug/1: "insert the {plug} in the {socket}"
      insert_plug/2: "connect the {plug} to the {socket}"
    modalities:
      required: [rgb_primary, rgb_wrist, joint_positions, gripper_width, force_torque]
      optional: [depth_primary, joint_velocities]

  # --- multi step ----------------------------------------------------------------------
  - id: stack_three_blocks
    family: multi_step
    needs_language: true
    slots: [bottom, middle, top]
    templates:
      stack_three_blocks/0: "stack the {middle} on the {bottom}, then the {top} on the {middle}"
      stack_three_blocks/1: "build a tower: {bottom} at the bottom, {middle} in the middle, {top} on top"
      stack_three_blocks/2: "put the {middle} on the {bottom} and then put the {top} on the {middle}"
    modalities:
      required: [rgb_primary, joint_positions, gripper_width]
      optional: [rgb_wrist, depth_primary, joint_velocities, force_torque]

  - id: put_away_in_drawer
    family: multi_step
    needs_language: true
    slots: [object, drawer]
    templates:
      put_away_in_drawer/0: "open the {drawer}, put the {object} inside and close it"
      put_away_in_drawer/1: "put the {object} away in the {drawer}"
      put_away_in_drawer/2: "store the {object} in the {drawer} and shut the drawer"
    modalities:
      required: [rgb_primary, joint_positions, gripper_width]
      optional: [rgb_wrist, depth_primary, joint_velocities, force_torque]

  - id: clear_table
    family: multi_step
    needs_language: true
    slots: [area, container]
    templates:
      clear_table/0: "put everything on the {area} into the {container}"
      clear_table/1: "clear the {area} by moving all objects into the {container}"
      clear_table/2: "tidy up the {area}, one object at a time, into the {container}"
    modalities:
      required: [rgb_primary, joint_positions, gripper_width]
      optional: [rgb_wrist, depth_primary, joint_velocities, force_torque]
