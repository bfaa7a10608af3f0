$schema: "https://json-schema.org/draft/2020-12/schema"
title: sssfab workflow configuration
description: >
  Every key of the workflow's config, with its default. Units: lengths in mm,
  coefficients in mm^-1, three channels R G B. Relative paths are relative to
  the working directory (the repository root when run as typed). Config files
  given with --configfile and sweep overrides are deep-merged onto
  config/config.yaml: mappings merge key by key, lists and scalars replace.
type: object
additionalProperties: false

$defs:
  name:
    type: string
    pattern: "^[A-Za-z0-9][A-Za-z0-9_.-]*$"
  rgb_coefficients:
    description: One coefficient per channel R G B (mm^-1).
    type: array
    items: {type: number, minimum: 0}
    minItems: 3
    maxItems: 3
  positive_xyz:
    description: Extent along x, y, z (mm).
    type: array
    items: {type: number, exclusiveMinimum: 0}
    minItems: 3
    maxItems: 3
  cutting_data:
    description: >
      Cutting data of one material, from which each tool's follow
      (sssfab.fab.mill.CuttingData.of): the surface speed (m/min), the chip
      load per tooth per mm of tool diameter (mm/mm), and the plunge feed as a
      fraction of the cutting feed.
    type: object
    additionalProperties: false
    required: [surface_speed_m_min, chip_load_per_mm, plunge_fraction]
    properties:
      surface_speed_m_min: {type: number, exclusiveMinimum: 0, maximum: 2000}
      chip_load_per_mm: {type: number, exclusiveMinimum: 0, maximum: 0.05}
      plunge_fraction: {type: number, exclusiveMinimum: 0, maximum: 1}
  positive_range:
    description: "[min, max] (mm^-1); min < max."
    type: array
    items: {type: number, exclusiveMinimum: 0}
    minItems: 2
    maxItems: 2

properties:
  run:
    description: Naming of this run (does not affect any result).
    type: object
    additionalProperties: false
    default: {}
    properties:
      name:
        description: >
          Name of the run; the readable index of its outputs is written to
          results/runs/<name>/ (with a sweep, results/runs/<name>/<variant>/).
        $ref: "#/$defs/name"
        default: sample

  seed:
    description: Seed of every random choice (k-means of the gamut, sample noise, Monte Carlo).
    type: integer
    minimum: 0
    default: 0

  eta:
    description: Refractive index shared by all basis materials (the paper uses 1.5).
    type: number
    minimum: 1.0
    default: 1.5

  materials:
    description: >
      The basis materials the machine can use, in order (a layout refers to them
      by name). Each gives either a measurement or sigma_a and sigma_s_prime.
    type: array
    minItems: 1
    default:
      - {name: marble, sigma_a: [0.0021, 0.0041, 0.0071], sigma_s_prime: [2.19, 2.62, 3.00]}
      - {name: skimmilk, sigma_a: [0.0014, 0.0025, 0.0142], sigma_s_prime: [0.70, 1.22, 1.90]}
    items:
      type: object
      additionalProperties: false
      required: [name]
      properties:
        name:
          description: Name of the material, unique in the list.
          $ref: "#/$defs/name"
        measurement:
          description: >
            Measured spot profile (EXR with header attributes pitch_mm,
            power_r, power_g, power_b, eta, material) fitted by the calibrate
            stage; null when sigma_a and sigma_s_prime are given.
          type: [string, "null"]
          format: measurement
          minLength: 1
          default: null
        sigma_a:
          description: Absorption coefficient per channel (mm^-1); null when measured.
          oneOf: [{$ref: "#/$defs/rgb_coefficients"}, {type: "null"}]
          default: null
        sigma_s_prime:
          description: Reduced scattering coefficient per channel (mm^-1); null when measured.
          oneOf: [{$ref: "#/$defs/rgb_coefficients"}, {type: "null"}]
          default: null
        eta:
          description: >
            Refractive index of a material given by its coefficients; null
            takes the top-level eta (a measured material's is in its file).
          oneOf: [{type: number, minimum: 1.0}, {type: "null"}]
          default: null

  calibration:
    description: >
      Fit of sigma_a and sigma_s_prime per channel of photon beam diffusion
      (its total that of radiative transfer) to each measured spot profile;
      the materials' eta is the top-level eta.
    type: object
    additionalProperties: false
    default: {}
    properties:
      r_min_mfp:
        description: >
          The fit starts this many transport mean free paths (1 / sigma_t')
          from the spot, where the diffusion model is poor closer in.
        type: number
        minimum: 0
        default: 1.0
      r_max_mm:
        description: >
          The fit ends at this radius (mm) at the latest; null: where the
          signal drops into the noise (see noise_floor).
        oneOf: [{type: number, exclusiveMinimum: 0}, {type: "null"}]
        default: null
      noise_floor:
        description: >
          An annulus of the measured profile counts as signal while its mean
          is above this many standard errors; the fit ends before the first
          that is not.
        type: number
        exclusiveMinimum: 0
        default: 10.0

  hardware:
    description: The machine and its layout constraints.
    type: object
    additionalProperties: false
    default: {}
    properties:
      name:
        description: Name of the machine (free text, for the records).
        type: string
        minLength: 1
        default: mill
      kind:
        description: How the layers are made.
        enum: [mill, printer]
        default: mill
      n_layers:
        description: >
          Number of layers of a column. Adjacent layers of the same material
          are one layer, so a single material can fill only one.
        type: integer
        minimum: 1
        default: 3
      min_layer_mm:
        description: Minimal thickness of a layer (mm); at least the voxel's z size.
        type: number
        exclusiveMinimum: 0
        default: 1.0
      voxel_mm:
        description: Voxel size along x, y, z (mm); z is the step of layer boundaries.
        $ref: "#/$defs/positive_xyz"
        default: [1.0, 1.0, 0.1]
      volume_mm:
        description: Size of the output volume along x, y, z (mm); z is its thickness.
        $ref: "#/$defs/positive_xyz"
        default: [130.0, 130.0, 130.0]
      max_boundary_step_mm:
        description: >
          Largest difference in depth of a layer boundary between neighbouring
          columns (mm, a whole number of z steps), or null for none. A mill's
          boundaries must be cuttable by its finishing tool from both sides
          (the split moves them at most fabrication.mill.max_boundary_shift_mm),
          so a heterogeneous volume for a mill needs this limit; a printer places
          every voxel and needs none.
        type: [number, "null"]
        exclusiveMinimum: 0
        default: null

  gamut:
    description: The precomputed layouts (paper Sec. 4.1) and the gamut map (Figure 4). Its k-means uses the top-level seed.
    type: object
    additionalProperties: false
    default: {}
    properties:
      cluster_tolerance:
        description: >
          k-means splits a cluster until every member is within this
          distance of its representative, relative to the representative's
          norm (Eq. 3).
        type: number
        exclusiveMinimum: 0
        default: 0.01
      max_clusters:
        description: >
          At most this many clusters per construction level (and in the final
          set): bounds the gamut's time and size when the tolerance would ask
          for more; the query's refinement makes up the difference.
        type: integer
        minimum: 1
        default: 2000
      n_k:
        description: Number of spatial-frequency samples of the Hankel-domain profiles.
        type: integer
        minimum: 8
        default: 64
      map:
        description: The grid of homogeneous materials over which the gamut map is drawn.
        type: object
        additionalProperties: false
        default: {}
        properties:
          sigma_s_prime:
            description: "[min, max] of the reduced scattering coefficient axis (mm^-1)."
            $ref: "#/$defs/positive_range"
            default: [0.1, 10.0]
          sigma_a:
            description: "[min, max] of the absorption coefficient axis (mm^-1)."
            $ref: "#/$defs/positive_range"
            default: [0.001, 1.0]
          n:
            description: Number of samples per axis.
            type: integer
            minimum: 2
            default: 24
          log_spacing:
            description: Space the samples logarithmically (else linearly).
            type: boolean
            default: true
          max_relative_error:
            description: >
              A material is in the gamut (in a channel) when its best
              layout's relative error (Eq. 5) there is below this. The
              default is homogeneous.warn_relative_error's: on this Eq. 5,
              relative to the target's energy, the paper's 1e-4 of Figure 4
              holds for a few grid materials only (2 of 576 on the mill
              sample).
            type: number
            exclusiveMinimum: 0
            default: 0.25

  target:
    description: >
      The BSSRDF to reproduce: exactly one of a homogeneous target (preset,
      sigma_a with sigma_s_prime, or measurement) or a heterogeneous one
      (sample, atlas or profiles); set the others to null when overriding a
      config that gives one.
    type: object
    additionalProperties: false
    default: {preset: marble}
    properties:
      preset:
        description: A material of the preset table (e.g. marble, skin1, ketchup).
        type: [string, "null"]
        default: null
      preset_table:
        description: CSV of preset coefficients (the Jensen et al. 2001 table shipped with the repository).
        type: string
        format: table
        minLength: 1
        default: config/reference/jensen2001.csv
      sigma_a:
        description: Absorption coefficient per channel (mm^-1), with sigma_s_prime.
        oneOf: [{$ref: "#/$defs/rgb_coefficients"}, {type: "null"}]
        default: null
      sigma_s_prime:
        description: Reduced scattering coefficient per channel (mm^-1), with sigma_a.
        oneOf: [{$ref: "#/$defs/rgb_coefficients"}, {type: "null"}]
        default: null
      eta:
        description: >
          Refractive index of the target; required with sigma_a and
          sigma_s_prime; null takes the preset's or the measurement's.
        oneOf: [{type: number, minimum: 1.0}, {type: "null"}]
        default: null
      measurement:
        description: A measured spot profile of the target (EXR, same format as a material's).
        type: [string, "null"]
        format: measurement
        minLength: 1
        default: null
      sample:
        description: >
          A built-in heterogeneous target, made by the sample stage from
          procedural maps of the preset table's materials (sssfab.samples):
          marble (veined) or jade (clouded); its size, pitch and window are
          the keys below, its noise the top-level seed.
        enum: [marble, jade, null]
        default: null
      atlas:
        description: >
          A heterogeneous target as an EXR atlas of windows: tile (y, x) of
          (2W+1) x (2W+1) pixels holds R_d from surface pixel (y, x) to the
          pixels around it (mm^-2), header attributes pitch_mm, window and
          form = windows (sssfab.io.read_window_atlas).
        type: [string, "null"]
        format: atlas
        minLength: 1
        default: null
      profiles:
        description: >
          A heterogeneous target in SubEdit form: the same atlas with form =
          profiles, tile (y, x) the profile P_x at each offset (symmetric).
        type: [string, "null"]
        format: atlas
        minLength: 1
        default: null
      size:
        description: Pixels (y, x) of a sample target; at most the machine's columns.
        type: array
        items: {type: integer, minimum: 1, maximum: 130}
        minItems: 2
        maxItems: 2
        default: [32, 32]
      pitch_mm:
        description: Pixel size of a sample target (mm); a whole number of the machine's voxels.
        type: number
        exclusiveMinimum: 0
        default: 1.0
      window:
        description: Window radius of a sample target (pixels).
        type: integer
        minimum: 1
        default: 12

  homogeneous:
    description: Homogeneous mapping of the target to a layout (paper Sec. 4.1).
    type: object
    additionalProperties: false
    default: {}
    properties:
      n_probe:
        description: Number of nearest clusters whose layouts are searched.
        type: integer
        minimum: 1
        default: 4
      n_starts:
        description: >
          Number of the best layouts found in those clusters that are each
          refined by moving layer boundaries; the best result is kept.
        type: integer
        minimum: 1
        default: 3
      warn_relative_error:
        description: >
          A target is reported as outside the gamut (a warning in the log, on
          the terminal and in the run's summary) where its best layout's
          relative error (Eq. 5) exceeds this: a homogeneous target's, or a
          heterogeneous target's pixels' (the share of them is named).
        type: number
        exclusiveMinimum: 0
        default: 0.25

  mapping:
    description: >
      Heterogeneous mapping (paper Sec. 4.2): the optimisation of the layer
      depths by diffusion (sssfab.mapping). The initialisation queries the
      gamut per pixel with the homogeneous section's settings.
    type: object
    additionalProperties: false
    default: {}
    properties:
      method:
        description: >
          paper: Polak-Ribiere conjugate gradients with a projected
          golden-section line search (Table 1); ccsaq or mma: nlopt's
          conservative approximations on a reparametrisation whose bounds are
          the per-column constraints (not for hardware with
          max_boundary_step_mm, whose constraint couples the columns).
        enum: [paper, ccsaq, mma]
        default: paper
      max_iterations:
        description: Iterations of the optimisation (for ccsaq and mma, iterations that lower the error).
        type: integer
        minimum: 0
        default: 3
      max_evaluations:
        description: Diffusion evaluations (objectives and gradients) at most.
        type: integer
        minimum: 1
        default: 30
      tolerance:
        description: The optimisation stops when an iteration lowers E by less than this fraction.
        type: number
        exclusiveMinimum: 0
        default: 1.0e-4
      max_step_mm:
        description: >
          Largest move of a boundary of the paper method's first line
          search (later ones: three times the last step), and of the nlopt
          methods' first step (mm).
        type: number
        exclusiveMinimum: 0
        default: 1.0
      line_search_steps:
        description: Objective evaluations of each golden-section line search (paper method).
        type: integer
        minimum: 2
        default: 4

  texture:
    description: >
      The colour texture of the top film (paper Sec. 3), iterated with the
      volume of a heterogeneous target (sssfab.texture).
    type: object
    additionalProperties: false
    default: {}
    properties:
      enabled:
        description: Make a texture (and a film); false leaves the volume as optimised.
        type: boolean
        default: true
      t_min:
        description: Lowest transmission the film's inks reach, per channel.
        type: number
        exclusiveMinimum: 0
        maximum: 1
        default: 0.2
      tolerance:
        description: The iteration stops when no pixel's transmission changes by more than this.
        type: number
        exclusiveMinimum: 0
        default: 0.01
      max_rounds:
        description: Texture updates at most; between two of them the depths are re-optimised for the film.
        type: integer
        minimum: 1
        default: 2
      iterations:
        description: Iterations of each re-optimisation of the depths.
        type: integer
        minimum: 0
        default: 1

  evaluate:
    description: >
      The evaluation of the volume as it will be made against the target
      (sssfab.evaluation): renders under the paper's lights (Sec. 6, Figures
      5, 7 and 8), error maps, profiles (Figure 6), the target on the gamut
      map, and the metrics.
    type: object
    additionalProperties: false
    default: {}
    properties:
      points:
        description: >
          Pixels [y, x] of the spot lights, the drawn line lights and the
          profiles; null: the centre of the target and the centres of its
          upper left and lower right quarters. Each must lie on the target.
        oneOf:
          - type: array
            minItems: 1
            items:
              type: array
              items: {type: integer, minimum: 0}
              minItems: 2
              maxItems: 2
          - type: "null"
        default: null
      line_step_px:
        description: >
          Step (pixels) of the line light's scan across the sample: a column
          of pixels at x = 0, step, 2 step, ...; the scan's images give E_r.
        type: integer
        minimum: 1
        default: 1
      disc_radius_mm:
        description: Radius (mm) of the circular light at the target's centre (Figure 7).
        type: number
        exclusiveMinimum: 0
        default: 4.0
      image_px:
        description: >
          Pixels of the square patch of surface a homogeneous target is
          rendered on (its windows reach across the patch).
        type: integer
        minimum: 3
        maximum: 65
        default: 31
      image_pitch_mm:
        description: Pixel size (mm) of a homogeneous target's renders.
        type: number
        exclusiveMinimum: 0
        default: 1.0

  verify:
    description: >
      The independent Monte Carlo check of the volume as made
      (sssfab.verification): MCX photon transport in its voxels for a light
      at each of evaluate.points, compared with the diffusion prediction
      and the target. Its photons are seeded by the top-level seed; MCX runs
      on the first OpenCL device pmcxcl finds (a GPU where there is one,
      else PoCL on the CPU).
    type: object
    additionalProperties: false
    default: {}
    properties:
      enabled:
        description: Run the check; false leaves it out of the workflow.
        type: boolean
        default: true
      photons:
        description: >
          Photons per point and channel. The standard error of a window
          pixel falls as 1/sqrt(photons); the report states the noise it
          leaves (verify.json, "noise").
        type: integer
        minimum: 100
        default: 30000
      extent_mm:
        description: >
          Half-width (mm) of the simulated block around each lit pixel; where
          it ends inside the volume its cut faces are black, and the power
          leaving there is reported ("cut_share").
        type: number
        exclusiveMinimum: 0
        default: 12.0
      depth_mm:
        description: >
          Depth (mm) of the simulated block below the top, at most the
          volume's; a cut bottom is black, as the volume's own.
        type: number
        exclusiveMinimum: 0
        default: 20.0
      voxel_mm:
        description: >
          Edge (mm) of the cubic Monte Carlo voxels; null is the volume's z
          step, so that boundaries on its z grid lie on voxel faces.
        type: [number, "null"]
        exclusiveMinimum: 0
        default: null

  diffusion:
    description: >
      The diffusion engine of the heterogeneous stages
      (sssfab.diffusion.engine.Engine.from_config): which implementation solves,
      where, and how finely.
    type: object
    additionalProperties: false
    default: {}
    properties:
      implementation:
        description: >
          reference (float64 NumPy/SciPy, multigrid-preconditioned conjugate
          gradients, lights probed in patterns) or opencl (pyopencl kernels,
          the same probing and the same column multigrid, on a GPU where
          there is one).
        enum: [reference, opencl]
        default: reference
      device:
        description: >
          OpenCL device as "platform:device" indices of pyopencl; null takes
          SSSFAB_OPENCL_DEVICE, then PYOPENCL_CTX, then the first GPU, then
          the first CPU device.
        type: [string, "null"]
        pattern: "^[0-9]+:[0-9]+$"
        default: null
      precision:
        description: OpenCL arithmetic; auto is double where the device has it.
        enum: [auto, double, single]
        default: auto
      simulation_z_mm:
        description: >
          Cell depth of the simulation grid (mm); null is the hardware's z
          voxel. Coarser cells cost accuracy: on the benchmark volume
          against 0.05 mm cells, 0.1 mm gives Eq. 5 errors below 1e-5 and
          totals within 0.3 percent, 0.2 mm 1.6e-4 and 1.5 percent, 0.3 mm
          6e-4 and 3.4 percent (tests/benchmarks/bench_diffusion.py
          --z-accuracy).
        type: [number, "null"]
        exclusiveMinimum: 0
        default: null
      simulation_z_growth:
        description: >
          1 for equal cells; above 1 a graded grid whose top cell is
          simulation_z_mm deep and each cell below this many times deeper
          than the one above, up to simulation_z_max_mm
          (sssfab.diffusion.engine.Engine.z_cells): fine where the light enters,
          coarse where the field is smooth. On the benchmark volume (6 mm)
          0.1 mm, 1.15 and 0.4 mm make 20 cells instead of 60; against
          0.05 mm cells they give Eq. 5 errors of 3e-6 and totals within
          0.3 percent for the reference set (as 0.1 mm cells do), 5e-5 and
          -1.0 percent for the translucent one (0.2 mm cells: 1e-5 and -0.3
          percent), and make the probed evaluation 2.8 times faster. The
          default, 1.3, grades the mill's 130 mm block into 23 cells (0.1 mm
          at the top, 30 mm at the bottom) and the printer's 30 mm into 17;
          on the mill sample's initial volume it gives Eq. 5 1.2e-4 and
          totals 1.1 percent low against 135 cells graded by 1.03 (1.15:
          38 cells, 3e-5 and 0.5 percent; tests/benchmarks/bench_mapping.py).
        type: number
        minimum: 1
        maximum: 2
        default: 1.3
      simulation_z_max_mm:
        description: Deepest cell of a graded grid (mm); null for no limit.
        type: [number, "null"]
        exclusiveMinimum: 0
        default: null
      tolerance:
        description: >
          Energy fraction of a light allowed outside its window (on the
          volume's most translucent column), and the probing error it
          bounds. The default, 1e-2, probes the 64 x 64 mill marble's
          lights 26 apart instead of 33 (1e-3): 1.6 times fewer solves.
          Against lights 46 apart solved to 1e-5, its windows' Eq. 5 is
          off by 5e-7 and their total by +0.16 percent (1e-3: 2e-9 and
          +0.007 percent), below the default z grid's own error (above).
          Volumes solved directly (direct_max_columns) are exact.
        type: number
        exclusiveMinimum: 0
        maximum: 0.1
        default: 0.01
      workers:
        description: Threads solving probing patterns at once (reference).
        type: integer
        minimum: 1
        default: 2
      direct_max_columns:
        description: >
          Volumes of up to this many columns are solved directly by the
          reference implementation, every light of a channel at once (block
          elimination in depth, sssfab.diffusion.direct: exact, about n^3
          per cell layer for n columns); larger ones are probed.
        type: integer
        minimum: 0
        default: 2500
      layered_totals:
        description: >
          Scale each column's sources and detectors so that the column,
          laterally uniform, reflects the layered model's total (radiative
          transfer at k = 0; sssfab.diffusion.normalisation), as the gamut
          predicts it; an optimisation keeps the gains of its start volume.
          false: the half-space normalisation alone, whose totals are up to
          5 percent off radiative transfer (low under a 1 mm absorbing top
          layer; tests/test_normalisation.py).
        type: boolean
        default: true

  fabrication:
    description: >
      Making the volume (paper Sec. 5): the mill's pieces and programs, the
      printer's job, the colour film.
    type: object
    additionalProperties: false
    default: {}
    properties:
      mill:
        description: The milling machine, its tools and how its programs cut.
        type: object
        additionalProperties: false
        default: {}
        properties:
          envelope_mm:
            description: Travel of the machine along x, y, z (the paper's Atrump M218, 660 x 460 x 610 mm).
            $ref: "#/$defs/positive_xyz"
            default: [660.0, 460.0, 610.0]
          min_piece_mm:
            description: Thinnest a milled piece may be anywhere (mm).
            type: number
            exclusiveMinimum: 0
            default: 1.0
          max_boundary_shift_mm:
            description: >
              Most that making a layer boundary cuttable by the finishing tool
              from both sides may move a column's boundary depth (mm); more stops
              the split with the boundary and column named.
            type: number
            exclusiveMinimum: 0
            default: 1.0
          boundary_tolerance_mm:
            description: >
              Largest interference allowed between the two pieces that meet at a
              boundary, each milled with the finishing tool from its own side (mm).
            type: number
            exclusiveMinimum: 0
            default: 0.02
          stock_allowance_mm:
            description: >
              Raw stock left above a piece's highest point in the thinnest
              block within stock_tolerance_mm, faced off by the program (mm).
            type: number
            exclusiveMinimum: 0
            default: 1.0
          stock_heights_mm:
            description: >
              The block thicknesses one can buy (mm): each piece is milled from
              the thinnest that holds it with the allowance and the tolerance;
              empty: a block made to the piece's exact height. The footprint
              is sawn to the piece's (x, y).
            type: array
            items: {type: number, exclusiveMinimum: 0}
            default: [3, 4, 5, 6, 8, 10, 12, 15, 20, 25, 30, 35, 40, 45, 50, 60, 70, 80, 90, 100, 110, 120, 130,
                      140, 150, 175, 200, 250, 300]
          stock_tolerance_mm:
            description: >
              How much thinner or thicker (mm) a block may be than its nominal
              thickness: the programs start from the thickest, so that every
              cut stays within stepdown_mm and every rapid clears the block.
            type: number
            minimum: 0
            default: 0.5
          tools:
            description: >
              The tool changer's end mills (the paper's machine holds 16, from 6
              mm to 0.5 mm): number, kind (flat or ball), diameter and flute
              length (mm), and for the job's tool table and library the number
              of flutes and the stick-out from the holder (mm; null: not
              known), as mounted.
            type: array
            minItems: 1
            items:
              type: object
              additionalProperties: false
              required: [number, kind, diameter_mm, flute_length_mm]
              properties:
                number: {type: integer, minimum: 1}
                kind: {enum: [flat, ball]}
                diameter_mm: {type: number, exclusiveMinimum: 0}
                flute_length_mm: {type: number, exclusiveMinimum: 0}
                flutes: {type: integer, minimum: 1, default: 2}
                stick_out_mm: {type: [number, "null"], exclusiveMinimum: 0, default: null}
            default:
              - {number: 1, kind: flat, diameter_mm: 6.0, flute_length_mm: 30.0}
              - {number: 2, kind: flat, diameter_mm: 3.0, flute_length_mm: 15.0}
              - {number: 3, kind: ball, diameter_mm: 2.0, flute_length_mm: 10.0}
              - {number: 4, kind: ball, diameter_mm: 1.0, flute_length_mm: 5.0}
              - {number: 5, kind: ball, diameter_mm: 0.5, flute_length_mm: 3.0}
          roughing_tool:
            description: Number of the flat end mill that roughs in levels.
            type: integer
            default: 1
          rest_tools:
            description: Tools (largest first) that clear what the roughing tool left where the finisher would cut too much.
            type: array
            items: {type: integer}
            default: [2]
          finishing_tool:
            description: Number of the tool of the finishing rasters; layer boundaries are made cuttable by it.
            type: integer
            default: 3
          stepdown_mm:
            description: Depth of cut per roughing level (mm).
            type: number
            exclusiveMinimum: 0
            default: 1.0
          roughing_stepover:
            description: Roughing stepover as a fraction of the tool diameter.
            type: number
            exclusiveMinimum: 0
            maximum: 1
            default: 0.4
          finish_allowance_mm:
            description: Material roughing and rest machining leave for the finisher (mm).
            type: number
            minimum: 0
            default: 0.2
          finishing_stepover_mm:
            description: >
              Largest distance between finishing raster lines (mm); a ball's
              lines are closer where finishing_scallop_mm needs it, a flat end
              mill's are this far apart.
            type: number
            exclusiveMinimum: 0
            default: 0.5
          finishing_scallop_mm:
            description: >
              Most material a ball's finishing may leave between its lines
              (mm; half the default boundary tolerance, each of the two pieces
              that meet there may leave it): its lines along x are spaced for
              it over slopes up to 0.4, lines along y run only where those
              leave more.
            type: number
            exclusiveMinimum: 0
            default: 0.01
          safe_height_mm:
            description: Height above the stock top of every rapid move (mm).
            type: number
            exclusiveMinimum: 0
            default: 5.0
          post:
            description: >
              The controller dialect of the programs: linuxcnc (RS-274/NGC,
              .ngc, path blending G64 P at chord_tolerance_mm) or fanuc (.nc,
              between "%" lines, an O program number per piece, G64 without a
              tolerance).
            enum: [linuxcnc, fanuc]
            default: linuxcnc
          work_offset:
            description: Work coordinate system of the programs; its origin is the stock's corner x = y = 0 on the table.
            enum: [G54, G55, G56, G57, G58, G59]
            default: G54
          chord_tolerance_mm:
            description: >
              Largest distance between a straight finishing move and the
              drop-cutter surface it follows (mm): sets the finishing sample spacing.
            type: number
            exclusiveMinimum: 0
            default: 0.002
          rapid_mm_min:
            description: Rapid traverse speed of the machine (mm/min), for the machining-time estimate.
            type: number
            exclusiveMinimum: 0
            default: 5000.0
          coolant:
            description: >
              What the programs command while cutting: flood coolant (M8),
              mist (M7), an air blast (on the mist output, M7: the chips of
              wax and plastics are blown clear), or dry (nothing commanded; the
              setup sheet says so). Every program stops it (M9) at its end.
            enum: [dry, flood, mist, air]
            default: air
          verify_pitch_mm:
            description: >
              Grid pitch of the material-removal simulation that checks each
              program for overcut, rapids through stock and pass depths (mm).
            type: number
            exclusiveMinimum: 0
            default: 0.2
          spindle_rpm:
            description: >
              The spindle's speed range [min, max] (rpm): each tool runs at its
              material's surface speed, held within it.
            type: array
            items: {type: number, exclusiveMinimum: 0}
            minItems: 2
            maxItems: 2
            default: [3000, 24000]
          max_feed_mm_min:
            description: The fastest cutting feed the machine is run at (mm/min).
            type: number
            exclusiveMinimum: 0
            default: 3000.0
          cutting:
            description: >
              Cutting data per material (by name) where given, else the
              default; each tool's spindle speed and feeds follow from it, its
              diameter and its flutes (the defaults: rigid plastics and
              machinable wax, a 6 mm two-flute end mill at about 16,000 rpm and
              950 mm/min, a 0.5 mm ball at 24,000 rpm and 120 mm/min).
            type: object
            additionalProperties: false
            default: {}
            properties:
              default:
                $ref: "#/$defs/cutting_data"
                default: {surface_speed_m_min: 300, chip_load_per_mm: 0.005, plunge_fraction: 0.25}
              materials:
                type: object
                default: {}
                additionalProperties: {$ref: "#/$defs/cutting_data"}
      printer:
        description: The multi-material printer's job (resin and support).
        type: object
        additionalProperties: false
        default: {}
        properties:
          resin:
            description: >
              Name of the basis material the printer builds with; the other is
              its support. Null: the first of materials.
            type: [string, "null"]
            default: null
          slice_mm:
            description: >
              Thickness of one slice image (mm): the printer's own layer (for
              example 0.027 mm); need not divide the volume's z step.
            type: number
            exclusiveMinimum: 0
            default: 0.1
          pixel_mm:
            description: >
              Pixel pitch of the slice images (mm), one number or [x, y] (a
              printer of 600 x 300 dpi: [0.04233, 0.08467]); need not divide
              the volume's columns.
            oneOf:
              - {type: number, exclusiveMinimum: 0}
              - {type: array, items: {type: number, exclusiveMinimum: 0}, minItems: 2, maxItems: 2}
            default: 0.1
          empty_colour:
            description: >
              Colour (#rrggbb) of the slice pixels where nothing is printed: the
              part of a last column, row or slice beyond the block. Voxel
              printers read black as empty; no material may take it.
            type: string
            pattern: "^#[0-9a-fA-F]{6}$"
            default: "#000000"
          cap_mm:
            description: Thickness of the resin cap printed over a support top layer and removed after printing (mm).
            type: number
            exclusiveMinimum: 0
            default: 0.3
      film:
        description: The colour film printed on a transparent sheet from the texture (paper Sec. 5).
        type: object
        additionalProperties: false
        default: {}
        properties:
          dpi:
            description: Resolution of the film printer (dots per inch).
            type: number
            exclusiveMinimum: 0
            default: 600
          texture:
            description: >
              Transmission of the film's inks per surface column, relative to
              the bare film (EXR, RGB in (0, 1], one pixel per column of the
              volume). Null: no film (the paper's homogeneous results carry no
              texture).
            type: [string, "null"]
            format: texture
            minLength: 1
            default: null
          ink_calibration:
            description: >
              Measured ink transmission: a CSV of printed patches, their ink
              coverages and their transmission under back light.
            type: string
            format: ink-calibration
            minLength: 1
            default: config/samples/film/ink_calibration.csv

  sweep:
    description: >
      Variants run together in one invocation: variant name -> overrides
      deep-merged onto this config (without run and sweep). Empty: the config
      itself is the only variant. Stages whose inputs agree across variants
      share one key and run once.
    type: object
    default: {}
    propertyNames: {$ref: "#/$defs/name"}
    additionalProperties:
      description: Overrides of this variant (any keys above except run and sweep).
      type: object
      propertyNames: {not: {enum: [run, sweep]}}
