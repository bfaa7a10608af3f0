$schema: "https://json-schema.org/draft/2020-12/schema"
title: sssfab job manifest
description: >
  The manifest.json of a job archive (sssfab.fab.package): what the machine
  makes, from which stock, with which tools and programs, and how the parts go
  together. Units: lengths in mm. Frames: a piece's files are in its machine
  frame (x, y on the table, Z up, the flat side on the table at Z = 0); the
  stack frame is x, y from the block's corner and Z = -depth below the viewed
  top face, so the block spans [0, X] x [0, Y] x [-T, 0]. File names are
  relative to the archive's root.
type: object
additionalProperties: false
required: [format, kind, units, machine, block, materials, volume, config_hash, versions]

$defs:
  name:
    type: string
    pattern: "^[A-Za-z0-9][A-Za-z0-9_.-]*$"
  file:
    description: A relative path inside the archive (no leading /, no .. part).
    type: string
    pattern: "^(?!.*(^|/)\\.\\.?(/|$))[A-Za-z0-9_.-]+(/[A-Za-z0-9_.-]+)*$"
  positive:
    type: number
    exclusiveMinimum: 0
  xyz:
    description: Extent along x, y, z (mm).
    type: array
    items: {$ref: "#/$defs/positive"}
    minItems: 3
    maxItems: 3
  rgb:
    description: One coefficient per channel R G B (mm^-1).
    type: array
    items: {type: number, minimum: 0}
    minItems: 3
    maxItems: 3
  row:
    type: array
    items: {type: number}
    minItems: 4
    maxItems: 4
  transform:
    description: >
      4 x 4 rigid transform, row-major (a list of 4 rows): machine frame ->
      stack frame, applied to column vectors (x, y, Z, 1).
    type: array
    prefixItems:
      - {$ref: "#/$defs/row"}
      - {$ref: "#/$defs/row"}
      - {$ref: "#/$defs/row"}
      - {const: [0, 0, 0, 1]}
    minItems: 4
    maxItems: 4

properties:
  format:
    description: Manifest format and version.
    const: sssfab-job/1
  kind:
    description: The machine that runs the job.
    enum: [mill, printer]
  units:
    const: mm
  machine:
    type: object
    additionalProperties: false
    required: [name, kind, voxel_mm, n_layers, min_layer_mm]
    properties:
      name: {$ref: "#/$defs/name"}
      kind: {enum: [mill, printer]}
      envelope_mm:
        description: Working range of the machine along X, Y, Z (mm).
        $ref: "#/$defs/xyz"
      voxel_mm: {$ref: "#/$defs/xyz"}
      n_layers: {type: integer, minimum: 1}
      min_layer_mm: {$ref: "#/$defs/positive"}
  block:
    description: The assembled block, [0, X] x [0, Y] x [0, T] in the stack frame (depth down).
    type: object
    additionalProperties: false
    required: [size_mm, volume_mm3]
    properties:
      size_mm: {$ref: "#/$defs/xyz"}
      volume_mm3: {$ref: "#/$defs/positive"}
  materials:
    description: The basis materials of the volume, by name; optics where known.
    type: array
    minItems: 1
    items:
      type: object
      additionalProperties: false
      required: [name]
      properties:
        name: {$ref: "#/$defs/name"}
        sigma_a: {$ref: "#/$defs/rgb"}
        sigma_s_prime: {$ref: "#/$defs/rgb"}
        eta: {type: number, minimum: 1}
  volume:
    description: The layered volume the job makes (sssfab.volume.LayeredVolume NPZ).
    $ref: "#/$defs/file"
  film:
    description: The colour transmission texture printed on the top film.
    $ref: "#/$defs/file"
  tools:
    description: The tools of the job's programs (the tool changer's table).
    type: array
    items:
      type: object
      additionalProperties: false
      required: [number, kind, diameter_mm, flute_length_mm]
      properties:
        number: {type: integer, minimum: 0}
        kind: {enum: [flat, ball]}
        diameter_mm: {$ref: "#/$defs/positive"}
        flute_length_mm: {$ref: "#/$defs/positive"}
        flutes: {type: integer, minimum: 1}
        stick_out_mm: {oneOf: [{$ref: "#/$defs/positive"}, {type: "null"}]}
  tool_table:
    description: The tools as LinuxCNC's tool table (mm; each tool's length offset Z to be measured at the machine).
    $ref: "#/$defs/file"
  tool_library:
    description: The tools as a JSON library (number, kind, diameter, flutes, flute length, stick-out).
    $ref: "#/$defs/file"
  pieces:
    description: The milled pieces.
    type: array
    items:
      type: object
      additionalProperties: false
      required: [name, layer, material, flat, flat_depth_mm, origin_mm, stock_mm, max_height_mm, volume_mm3,
                 tools, files, to_stack]
      properties:
        name: {$ref: "#/$defs/name"}
        layer: {type: integer, minimum: 0}
        material: {$ref: "#/$defs/name"}
        flat:
          description: "The side that is flat: bottom (milled as it lies) or top (turned over about x)."
          enum: [top, bottom]
        flat_depth_mm: {type: number, minimum: 0}
        origin_mm:
          description: >
            The piece's place in the stack: the stack-frame corner (x, y mm) of its
            footprint, inside the block's (a layer tiled laterally has pieces smaller
            than the block); to_stack moves the machine frame's footprint there.
          type: array
          items: {type: number}
          minItems: 2
          maxItems: 2
        stock_mm:
          description: Size of the stock block (x, y, z mm).
          $ref: "#/$defs/xyz"
        max_height_mm:
          description: Highest point of the shaped side above the table (mm).
          type: number
          minimum: 0
        volume_mm3: {$ref: "#/$defs/positive"}
        tools:
          description: Numbers of the tools the piece's program uses, in order of use.
          type: array
          items: {type: integer, minimum: 0}
          minItems: 1
        files:
          type: object
          additionalProperties: false
          required: [gcode, step, stl]
          properties:
            gcode: {$ref: "#/$defs/file"}
            step: {$ref: "#/$defs/file"}
            stl: {$ref: "#/$defs/file"}
        to_stack: {$ref: "#/$defs/transform"}
        program:
          description: The piece's program at a glance (the machining time at its programmed feeds, min).
          type: object
          additionalProperties: false
          required: [lines, minutes, cutting]
          properties:
            lines: {type: integer, minimum: 1}
            minutes: {type: number, minimum: 0}
            cutting:
              description: Each tool's spindle speed (rpm) and feeds (mm/min) in the piece's material.
              type: array
              minItems: 1
              items:
                type: object
                additionalProperties: false
                required: [tool, spindle_rpm, feed_mm_min, plunge_mm_min]
                properties:
                  tool: {type: integer, minimum: 0}
                  spindle_rpm: {$ref: "#/$defs/positive"}
                  feed_mm_min: {$ref: "#/$defs/positive"}
                  plunge_mm_min: {$ref: "#/$defs/positive"}
  milling:
    description: How the pieces are set up on the mill (the same for every piece).
    type: object
    additionalProperties: false
    required: [work_offset, coolant, workholding, stock_tolerance_mm]
    properties:
      work_offset: {enum: [G54, G55, G56, G57, G58, G59]}
      coolant: {enum: [dry, flood, mist, air]}
      workholding: {type: string}
      stock_tolerance_mm:
        description: How much thinner or thicker a block may be than its stock_mm (mm); the programs are safe for all.
        type: number
        minimum: 0
  assembly_step:
    description: STEP of the whole stack, each piece placed by its to_stack and coloured by its material.
    $ref: "#/$defs/file"
  assembly_order:
    description: Piece names in the order they are glued, bottom piece first.
    type: array
    items: {$ref: "#/$defs/name"}
  printer:
    description: The printer's files; the printer makes the whole block in one job.
    type: object
    additionalProperties: false
    required: [model_3mf, meshes, slices]
    properties:
      model_3mf: {$ref: "#/$defs/file"}
      meshes:
        description: One mesh per material (stack frame).
        type: array
        minItems: 1
        items:
          type: object
          additionalProperties: false
          required: [material, file]
          properties:
            material: {$ref: "#/$defs/name"}
            file: {$ref: "#/$defs/file"}
      slices:
        description: >
          Voxel slice images in print order: slice 0 lies on the build tray (the
          block's bottom face), the last is the top slice.
        type: array
        minItems: 1
        items: {$ref: "#/$defs/file"}
      slicing:
        description: >
          How the slices are made: slice thickness and pixel size (mm; x, y),
          resolution (dpi), image size (px), the order, the image rows, the
          build frame, each material's colour and the empty colour.
        type: object
        additionalProperties: false
        required: [slice_mm, pixel_mm, dpi, width_px, height_px, order, image_rows, build_frame, colours,
                   empty_colour]
        properties:
          slice_mm: {$ref: "#/$defs/positive"}
          pixel_mm: {type: array, items: {$ref: "#/$defs/positive"}, minItems: 2, maxItems: 2}
          dpi: {type: array, items: {$ref: "#/$defs/positive"}, minItems: 2, maxItems: 2}
          width_px: {type: integer, minimum: 1}
          height_px: {type: integer, minimum: 1}
          order: {type: string}
          image_rows: {type: string}
          build_frame: {type: string}
          colours: {type: object, additionalProperties: {type: string, pattern: "^#[0-9A-F]{6}$"}}
          empty_colour: {type: string, pattern: "^#[0-9A-F]{6}$"}
      cap:
        description: A layer printed on top of the block for printing only, removed after printing.
        type: object
        additionalProperties: false
        required: [material, thickness_mm]
        properties:
          material: {$ref: "#/$defs/name"}
          thickness_mm: {$ref: "#/$defs/positive"}
  target:
    description: >
      What the job reproduces and how well the mapping predicts it: the
      target's name and source (the config's target section), its coefficients
      where given, and Eq. 5 of the final volume against it.
    type: object
    additionalProperties: false
    minProperties: 1
    properties:
      name: {type: string, minLength: 1}
      source:
        description: Where the target comes from (sssfab.targets.TargetSpec.source).
        enum: [preset, sigma_a/sigma_s_prime, measurement, sample, atlas, profiles]
      sigma_a: {$ref: "#/$defs/rgb"}
      sigma_s_prime: {$ref: "#/$defs/rgb"}
      relative_error:
        description: >
          Eq. 5 (dimensionless) of the final volume against the target, from the
          metrics of the stage that made it (through the film where the texture
          stage made one).
        type: number
        minimum: 0
  config_hash:
    description: The key of the job's stage (hash of the settings it depends on).
    type: string
    pattern: "^[0-9a-f]{8,64}$"
  versions:
    description: Versions of sssfab and the packages that made the files.
    type: object
    required: [sssfab]
    additionalProperties: {type: string, minLength: 1}
  provenance:
    description: >
      Where the job came from (sssfab.provenance): the workflow's git commit
      and whether tracked files differed from it (null outside git), the
      machine and Python, the package versions, and per stage that led to
      the job its key, its config sections and the sha256 of the user files
      it read.
    type: object
    required: [commit, modified, machine, versions, stages]
    properties:
      commit: {type: [string, "null"]}
      modified: {type: [boolean, "null"]}
      machine: {type: object}
      versions: {type: object, additionalProperties: {type: string}}
      stages:
        type: object
        additionalProperties:
          type: object
          required: [key, params, files]
          properties:
            key: {type: string}
            params: {type: object}
            files: {type: object, additionalProperties: {type: string}}

# A key that a kind of job must not have is `not: {}` with a description, which the
# validator reports as the error (a plain `false` schema loses the key's path).
allOf:
  - if: {properties: {kind: {const: mill}}}
    then:
      required: [tools, tool_table, tool_library, pieces, assembly_order, assembly_step]
      properties:
        pieces: {minItems: 1}
        printer: {not: {}, description: a mill job has no printer section}
  - if: {properties: {kind: {const: printer}}}
    then:
      required: [printer]
      properties:
        pieces: {not: {}, description: "a printer job has no pieces: the printer makes the whole block"}
        tools: {not: {}, description: a printer job has no milling tools}
        assembly_order: {not: {}, description: a printer job has no assembly order}
        assembly_step: {not: {}, description: a printer job has no assembly of pieces}
        tool_table: {not: {}, description: a printer job has no milling tools}
        milling: {not: {}, description: a printer job has no milling set-up}
        tool_library: {not: {}, description: a printer job has no milling tools}
