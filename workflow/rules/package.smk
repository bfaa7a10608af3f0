def package_input(wildcards):
    """What goes into the job: the machine's files, the materials, the volume as it will be made, the film."""
    upstream = stage_record("package", wildcards.key)["upstream"]
    files = {
        "cad_files": stage_outputs("cad", upstream["cad"])["files"],
        "cad_report": stage_outputs("cad", upstream["cad"])["report"],
        "materials": stage_outputs("calibrate", upstream["calibrate"])["materials"],
    }
    if "split" in upstream:
        files["pieces"] = stage_outputs("split", upstream["split"])["pieces"]
        files["volume"] = stage_outputs("split", upstream["split"])["volume"]
    else:
        files["volume"] = stage_outputs("homogeneous", upstream["homogeneous"])["volume"]
    if "film" in upstream:
        files["film"] = stage_outputs("film", upstream["film"])["image"]
    return files


rule package:
    """One job archive for the machine: manifest, setup sheet, files and checksums."""
    input:
        unpack(package_input),
    output:
        archive="results/package/{key}/job.zip",
        manifest="results/package/{key}/manifest.json",
        setup=report(
            "results/package/{key}/setup.html",
            caption="../report/package.rst",
            category="Fabrication",
        ),
    params:
        hardware=stage_params("package", "hardware"),
        machine=stage_params("package", "machine"),
        config_key=lambda wildcards: wildcards.key,
    log:
        "logs/package/{key}.log",
    benchmark:
        "benchmarks/package/{key}.tsv"
    threads: 1
    resources:
        mem_mb=4000,
        runtime=10,
    conda:
        "../../envs/sssfab.yaml"
    script:
        "../scripts/package.py"
