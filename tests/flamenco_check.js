// Runs the Flamenco job type in node with a stand-in for Flamenco's `author` API and
// prints the compiled tasks as JSON (tests/test_flamenco.py reads them).
const fs = require("fs");
const vm = require("vm");

const [jobTypePath, settingsJson] = process.argv.slice(2);
const tasks = [];
const sandbox = {
  author: {
    Task: (name, type) => ({ name, type, commands: [], addCommand(c) { this.commands.push(c); } }),
    Command: (name, parameters) => ({ name, parameters }),
  },
  print: console.log,
};
vm.createContext(sandbox);
vm.runInContext(fs.readFileSync(jobTypePath, "utf8") + "\nthis.JOB_TYPE = JOB_TYPE;", sandbox);
const job = { settings: JSON.parse(settingsJson), addTask: (t) => tasks.push(t) };
try {
  sandbox.compileJob(job);
} catch (e) {
  console.log(JSON.stringify({ error: String(e) }));
  process.exit(3);
}
console.log(JSON.stringify({ jobType: sandbox.JOB_TYPE, tasks }));
