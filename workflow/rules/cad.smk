def cad_input(wildcards):
    """The mill's pieces and the volume as it will be made (from split), or the printer's volume."""
    upstream = stage_record("cad", wildcards.key)["upstream"]
    if "split" in upstream:
        outputs = stage_outputs("split", upstream["split"])
        return {"pieces": outputs["pieces"], "volume": outputs["volume"]}
    return {"volume": stage_outputs("homogeneous", upstream["homogeneous"])["volume"]}


rule cad:
    """The machine's files: per milled piece STEP, STL and a verified G-code program, or the printer's 3MF, meshes and slices."""
    input:
        unpack(cad_input),
    output:
        files=directory("results/cad/{key}/files"),
        report="results/cad/{key}/cad.json",
    params:
        hardware=stage_params("cad", "hardware"),
        machine=stage_params("cad", "machine"),
    log:
        "logs/cad/{key}.log",
    benchmark:
        "benchmarks/cad/{key}.tsv"
    threads: 2
    resources:
        mem_mb=8000,
        runtime=30,
    conda:
        "../../envs/sssfab.yaml"
    script:
        "../scripts/cad.py"
