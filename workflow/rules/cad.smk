rule cad:
    """The machine's files: per milled piece STEP, STL and a verified G-code program, or the printer's 3MF, meshes and slices."""
    input:
        unpack(stage_rule_inputs("cad")),
    output:
        **stage_rule_outputs("cad"),
    params:
        **stage_rule_params("cad"),
    log:
        stage_log("cad"),
    benchmark:
        stage_benchmark("cad")
    threads: 2
    resources:
        mem_mb=8000,
        runtime=30,
    conda:
        "../../envs/sssfab.yaml"
    script:
        "../scripts/cad.py"
