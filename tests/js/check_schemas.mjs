// Foxglove Studio's field-list rules over JSON schemas given on stdin as {"name": schema, ...};
// with --official, also over every official schema of @foxglove/schemas (they must all pass: the rules
// are neither stricter nor looser than what Studio reads). Prints {"problems": {name: [...]}, "official": {...}}.
import { readFileSync } from "node:fs";
import { fieldListProblems, officialSchemaNames, officialSchemaByTitle, print } from "./common.mjs";

const given = JSON.parse(readFileSync(0, "utf8"));
const problems = Object.fromEntries(Object.entries(given).map(([name, schema]) => [name, fieldListProblems(schema)]));
const result = { problems };
if (process.argv.includes("--official")) {
  result.official = Object.fromEntries(
    officialSchemaNames.map((title) => [title, fieldListProblems(officialSchemaByTitle(title))]),
  );
}
print(result);
