// Shared by the checks: the pinned packages (installed outside the repository, see
// tests/integration/test_foxglove_node.py), the validators, and Foxglove Studio's field-list rules.
import { createRequire } from "node:module";
import { join } from "node:path";

const modules = process.env.TVC_NODE_MODULES;
if (!modules) {
  throw new Error("TVC_NODE_MODULES is not set: the pytest wrapper installs the packages and sets it");
}
export const require = createRequire(join(modules, "tvc-checks.cjs"));

const Ajv = require("ajv").default;
const addFormats = require("ajv-formats").default;
const officialSchemas = require("@foxglove/schemas/jsonschema");

export function makeAjv() {
  const ajv = new Ajv({ allErrors: true, strict: false });
  addFormats(ajv);
  return ajv;
}

/** The official JSON schema of a `foxglove.X` schema name, or undefined. */
export function officialSchema(name) {
  if (!name.startsWith("foxglove.")) return undefined;
  return officialSchemas[name.slice("foxglove.".length)];
}

export const officialSchemaNames = Object.values(officialSchemas)
  .filter((s) => s && typeof s === "object" && typeof s.title === "string")
  .map((s) => s.title);

export function officialSchemaByTitle(title) {
  return Object.values(officialSchemas).find((s) => s && s.title === title);
}

const SCALARS = new Set(["boolean", "string", "number", "integer"]);

/**
 * Foxglove Studio's rules for the field list it builds from a JSON-schema channel: the root and every
 * object have a single `type: "object"` and `properties`; every field has one string `type` (or a
 * `oneOf` of numeric constants, an enum); arrays have `items` of one scalar or object type; strings
 * carry no contentEncoding other than base64. Studio drops the whole topic on the first violation; this
 * lists every violation, each as "path: problem".
 */
export function fieldListProblems(schema) {
  const problems = [];
  const objectNode = (node, path) => {
    const where = path.length ? path.join(".") : "(root)";
    if (node.type !== "object") {
      problems.push(`${where}: object expected with "type": "object", found type ${JSON.stringify(node.type)}`);
      return;
    }
    if (node.properties === null || typeof node.properties !== "object" || Array.isArray(node.properties)) {
      problems.push(`${where}: object without "properties"`);
      return;
    }
    for (const [name, field] of Object.entries(node.properties)) fieldNode(field, [...path, name]);
  };
  const fieldNode = (field, path) => {
    const where = path.join(".");
    if (Array.isArray(field.oneOf)) {
      if (!field.oneOf.every((alt) => typeof alt.const === "number")) {
        problems.push(`${where}: oneOf alternatives must all be numeric constants`);
      }
      return;
    }
    const t = field.type;
    if (typeof t !== "string") {
      problems.push(`${where}: one string type expected, found ${JSON.stringify(t)}`);
      return;
    }
    if (t === "object") return objectNode(field, path);
    if (t === "string") {
      if (field.contentEncoding !== undefined && field.contentEncoding !== "base64") {
        problems.push(`${where}: unsupported contentEncoding ${JSON.stringify(field.contentEncoding)}`);
      }
      return;
    }
    if (SCALARS.has(t)) return;
    if (t !== "array") {
      problems.push(`${where}: unsupported type ${JSON.stringify(t)}`);
      return;
    }
    const items = field.items;
    if (items === null || typeof items !== "object" || Array.isArray(items)) {
      problems.push(`${where}: array without "items"`);
      return;
    }
    const it = items.type;
    if (typeof it !== "string") {
      problems.push(`${where}[]: one string item type expected, found ${JSON.stringify(it)}`);
    } else if (it === "object") {
      objectNode(items, [...path.slice(0, -1), `${path[path.length - 1]}[]`]);
    } else if (!SCALARS.has(it)) {
      problems.push(`${where}[]: unsupported item type ${JSON.stringify(it)}`);
    } else if (it === "string" && items.contentEncoding !== undefined) {
      problems.push(`${where}[]: unsupported contentEncoding ${JSON.stringify(items.contentEncoding)} on array items`);
    }
  };
  if (schema === null || typeof schema !== "object") return ["(root): not a JSON schema object"];
  objectNode(schema, []);
  return problems;
}

/** ajv errors as short strings, at most `limit`. */
export function errorText(errors, limit = 5) {
  return (errors ?? []).slice(0, limit).map((e) => `${e.instancePath || "/"} ${e.message}`);
}

export function print(result) {
  process.stdout.write(JSON.stringify(result, (_k, v) => (typeof v === "bigint" ? Number(v) : v)) + "\n");
}
