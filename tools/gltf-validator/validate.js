// Validate one glTF / GLB file with the Khronos glTF validator; prints its JSON report.
// Usage: node tools/gltf-validator/validate.js FILE.glb  (exit 0: validated, whatever it found)
"use strict";
const fs = require("fs");
const validator = require("gltf-validator");

const path = process.argv[2];
if (!path) {
  console.error("usage: node validate.js FILE.glb");
  process.exit(2);
}
validator
  .validateBytes(new Uint8Array(fs.readFileSync(path)), { uri: path, maxIssues: 1000 })
  .then((report) => process.stdout.write(JSON.stringify(report)))
  .catch((error) => {
    console.error(String(error));
    process.exit(1);
  });
