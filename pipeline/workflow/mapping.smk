# Rules of the mapping stage (owned by that stage's developer).
# Local editing of cross-surface maps with ILSCM (thesis ch. 3): `map_edit_example` writes a
# ground-truth example from the base head (two ICT identities, B remeshed, an initial map drifted
# in one region, landmark pairs); `map_edit` edits a map (an example's or one listed under
# mapping.edits with your own meshes, map and landmark JSON) and writes the HTML report.
MAPPING = config["mapping"]
MAP_EXAMPLES = {e["name"]: e for e in MAPPING["examples"]}
MAP_EDITS = {e["name"]: e for e in MAPPING["edits"]}


rule map_edit_example:
    output:
        mesh_a=f"{OUT}/map_edit/examples/{{name}}/mesh_a.ply",
        mesh_b=f"{OUT}/map_edit/examples/{{name}}/mesh_b.ply",
        map=f"{OUT}/map_edit/examples/{{name}}/map_initial.npz",
        truth=f"{OUT}/map_edit/examples/{{name}}/map_truth.npz",
        landmarks=f"{OUT}/map_edit/examples/{{name}}/landmarks.json",
    params:
        ex=lambda wc: MAP_EXAMPLES[wc.name],
        folder=f"{OUT}/map_edit/examples/{{name}}",
    log:
        f"{LOGS}/map_edit_example/{{name}}.log",
    shell:
        "scan3dmm map-edit-example --region {params.ex[region]} --seed {params.ex[seed]}"
        " --remesh {params.ex[remesh]} --amplitude {params.ex[amplitude]} --out {params.folder} > {log} 2>&1"


def _map_edit_inputs(wc):
    if wc.name in MAP_EDITS:
        e = MAP_EDITS[wc.name]
        files = {k: e[k] for k in ("mesh_a", "mesh_b", "map", "landmarks")}
        if e.get("truth"):
            files["truth"] = e["truth"]
        return files
    ex = f"{OUT}/map_edit/examples/{wc.name}"
    return {"mesh_a": f"{ex}/mesh_a.ply", "mesh_b": f"{ex}/mesh_b.ply", "map": f"{ex}/map_initial.npz",
            "landmarks": f"{ex}/landmarks.json", "truth": f"{ex}/map_truth.npz"}


rule map_edit:
    input:
        unpack(_map_edit_inputs),
    output:
        status=f"{OUT}/map_edit/{{name}}/status.json",
    params:
        folder=f"{OUT}/map_edit/{{name}}",
        truth=lambda wc, input: f"--truth {input.truth}" if "truth" in input.keys() else "",
        to_mm=lambda wc: MAP_EDITS.get(wc.name, {}).get("to_mm", 1.0),
        p=MAPPING,
    log:
        f"{LOGS}/map_edit/{{name}}.log",
    shell:
        "scan3dmm map-edit {input.mesh_a} {input.mesh_b} --map {input.map} --landmarks {input.landmarks}"
        " {params.truth} --to-mm {params.to_mm} --lambda0 {params.p[lambda0]} --xi {params.p[xi]}"
        " --mu {params.p[mu]} --max-iter {params.p[max_iter]} --out {params.folder} --record-failure > {log} 2>&1"


# The ground-truth examples are demo examples (config `examples`); edits the user lists always run.
ALL_TARGETS += expand(f"{OUT}/map_edit/{{name}}/status.json",
                      name=(list(MAP_EXAMPLES) if RUN_EXAMPLES else []) + list(MAP_EDITS))
