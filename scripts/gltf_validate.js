#!/usr/bin/env node
// Validate a .glb / .gltf with Khronos' glTF-Validator (npm `gltf-validator`, installed into
// .tools/ by scripts/setup.sh) and print its report as one JSON object on stdout.
//   node scripts/gltf_validate.js FILE.glb
// Exit status: 0 when the report has no errors and no warnings, 1 otherwise, 2 on bad usage.
"use strict";
const fs = require("fs");
const path = require("path");

function loadValidator() {
  const local = path.join(__dirname, "..", ".tools", "node_modules", "gltf-validator");
  try {
    return require(local);
  } catch (e) {
    return require("gltf-validator");   // from NODE_PATH or a global install
  }
}

async function main() {
  const file = process.argv[2];
  if (!file) {
    console.error("usage: gltf_validate.js FILE.glb");
    process.exit(2);
  }
  const validator = loadValidator();
  const data = new Uint8Array(fs.readFileSync(file));
  const report = await validator.validateBytes(data, {
    uri: path.basename(file),
    maxIssues: 1000,
    writeTimestamp: false,
    externalResourceFunction: (uri) =>
      new Promise((resolve, reject) => {
        fs.readFile(path.resolve(path.dirname(file), decodeURIComponent(uri)), (err, buf) =>
          err ? reject(err.toString()) : resolve(new Uint8Array(buf)));
      }),
  });
  process.stdout.write(JSON.stringify(report) + "\n");
  process.exit(report.issues.numErrors === 0 && report.issues.numWarnings === 0 ? 0 : 1);
}

main().catch((e) => {
  console.error(`gltf_validate: ${e}`);
  process.exit(2);
});
