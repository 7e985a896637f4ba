// Validate a .glb with the Khronos glTF validator; print its report summary; exit 1 on errors.
import fs from 'fs';
import validator from 'gltf-validator';

const path = process.argv[2];
if (!path) {
  console.error('usage: node validate.mjs FILE.glb');
  process.exit(2);
}
const report = await validator.validateBytes(new Uint8Array(fs.readFileSync(path)), {uri: path, maxIssues: 100});
const issues = report.issues;
console.log(JSON.stringify({file: path, validator: report.validatorVersion, errors: issues.numErrors,
  warnings: issues.numWarnings, infos: issues.numInfos, hints: issues.numHints,
  messages: issues.messages.map(m => `${m.severity === 0 ? 'error' : m.severity === 1 ? 'warning' : 'info'} ${m.code} ${m.pointer || ''}: ${m.message}`)}, null, 1));
process.exit(issues.numErrors > 0 ? 1 : 0);
