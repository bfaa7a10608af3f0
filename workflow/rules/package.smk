rule package:
    """One job archive for the machine: manifest, setup sheet, files and checksums."""
    input:
        unpack(stage_rule_inputs("package")),
    output:
        **stage_rule_outputs("package"),
    params:
        **stage_rule_params("package"),
        provenance=stage_provenance("package"),
    log:
        stage_log("package"),
    benchmark:
        stage_benchmark("package")
    threads: 1
    resources:
        mem_mb=4000,
        runtime=10,
    conda:
        "../../envs/sssfab.yaml"
    script:
        "../scripts/package.py"
