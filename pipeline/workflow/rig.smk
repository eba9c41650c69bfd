# Rules of the rig stage.
# Rig transfer (thesis ch. 2): the MakeHuman rig onto morphed, remeshed bodies -> skinned GLBs.
RIG = config["rig"]
RIG_DEMO = {t["name"]: t for t in RIG["demo_targets"]}


rule rig_demo_target:
    output:
        mesh=f"{OUT}/rig/targets/{{name}}.ply",
        markers=f"{OUT}/rig/targets/{{name}}.markers.json",
        truth=f"{OUT}/rig/targets/{{name}}.truth.npz",
    params:
        morph=lambda wc: RIG_DEMO[wc.name]["morph"],
        vertices=lambda wc: RIG_DEMO[wc.name].get("vertices", 0),
        folder=f"{OUT}/rig/targets",
    log:
        f"{LOGS}/rig_demo_target/{{name}}.log",
    shell:
        "scan3dmm rig-demo-target --out {params.folder} --morph {params.morph} --vertices {params.vertices}"
        " --name {wildcards.name} > {log} 2>&1"


rule rig_transfer:
    input:
        mesh=rules.rig_demo_target.output.mesh,
        markers=rules.rig_demo_target.output.markers,
        truth=rules.rig_demo_target.output.truth,
    output:
        status=f"{OUT}/rig/{{name}}/status.json",
    params:
        source=RIG["source"],
        folder=f"{OUT}/rig/{{name}}",
        validate="--validate" if RIG["validate_gltf"] else "",
        iterations=RIG["iterations"],
        k=RIG["max_influences"],
        weights=RIG["weights"],
    log:
        f"{LOGS}/rig_transfer/{{name}}.log",
    shell:
        "scan3dmm rig-transfer {params.source} {input.mesh} --target-markers {input.markers}"
        " --ground-truth {input.truth} --iterations {params.iterations} --max-influences {params.k}"
        " --weights {params.weights}"
        " {params.validate} --back-and-forth --out {params.folder} --record-failure > {log} 2>&1"


# The rig bodies are demo examples: built by default only in the demo build (config `examples`).
if RUN_EXAMPLES:
    ALL_TARGETS += expand(f"{OUT}/rig/{{name}}/status.json", name=list(RIG_DEMO))
