// SPDX-License-Identifier: GPL-3.0-or-later
// Flamenco custom job type: one Face Tissue pipeline run per CT scan, on the farm.
//
// Install: copy this file into the Manager's `scripts/` folder (next to
// flamenco-manager) and restart the Manager; "Face Tissue" then appears as a job type.
// Every Worker needs Blender with the Face Tissue extension installed (the zip from
// `make build`), and the scans, the face and the output folder on shared storage.
// Each task runs:
//   blender -b --command facetissue run --ct SCAN --face FACE --out OUT/NAME.blend
//           [--export OUT/NAME.EXT] [--max-thickness T]

const JOB_TYPE = {
  label: "Face Tissue",
  description: "CT scans and a face mesh to facial tissue models, one task per scan",
  settings: [
    {
      key: "scans",
      type: "string",
      required: true,
      description:
        "CT scans on shared storage, one per line or separated by ';' (DICOM folders, " +
        ".nrrd, .nii(.gz) or .tif files)",
    },
    { key: "face", type: "string", subtype: "file_path", required: true,
      description: "Face mesh (.obj) registered onto every scan" },
    { key: "output_dir", type: "string", subtype: "dir_path", required: true,
      description: "Where each scan's .blend (and export) goes" },
    { key: "export_ext", type: "string", default: ".vtu",
      choices: ["", ".vtu", ".msh", ".inp", ".feb", ".json", ".csv"],
      description: "Also export each tissue in this format (empty: only the .blend)" },
    { key: "max_thickness", type: "float", default: 0.0,
      description: "Metres; thicker hits are filled from the neighbours (0: no limit)" },
  ],
};

function scanList(text) {
  return String(text)
    .split(/[\n;]/)
    .map((s) => s.trim())
    .filter((s) => s.length > 0);
}

function scanName(scan) {
  const base = scan.replace(/[\\/]+$/, "").split(/[\\/]/).pop();
  return base.replace(/\.nii\.gz$/i, "").replace(/\.(nrrd|nhdr|nii|tiff?|dcm)$/i, "");
}

function joinPath(dir, name) {
  return dir.replace(/[\\/]+$/, "") + "/" + name;
}

function compileJob(job) {
  const settings = job.settings;
  const scans = scanList(settings.scans);
  if (scans.length === 0) {
    throw "Face Tissue: no scans given";
  }
  const seen = {};
  for (const scan of scans) {
    let name = scanName(scan);
    if (seen[name] !== undefined) {
      seen[name] += 1;
      name = name + "_" + seen[name];
    } else {
      seen[name] = 0;
    }
    const args = ["--command", "facetissue", "run", "--ct", scan, "--face", settings.face,
                  "--out", joinPath(settings.output_dir, name + ".blend")];
    if (settings.export_ext) {
      args.push("--export", joinPath(settings.output_dir, name + settings.export_ext));
    }
    if (settings.max_thickness > 0) {
      args.push("--max-thickness", String(settings.max_thickness));
    }
    const task = author.Task("tissue-" + name, "blender");
    task.addCommand(author.Command("blender-render", {
      exe: "{blender}",
      exeArgs: "{blenderArgs}",
      argsBefore: args,
      blendfile: "",
      args: [],
    }));
    job.addTask(task);
  }
}
