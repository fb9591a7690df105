// Forms built from a pydantic model's JSON schema: nested sections become fieldsets, numbers get
// their bounds (checked again on submit, and by the server), enums become selects, Optional fields
// accept an empty value (null), lists and tuples are comma-separated. Defaults are shown.

import { el } from "./api.js";

/** A description in the page's words: Sphinx roles (:mod:`training.trainer`) and ``code`` marks go. */
export function words(text) {
  return text ? text.replace(/:[a-z]+:`~?([^`]+)`/g, "$1").replace(/``([^`]+)``/g, "$1") : text;
}

function resolve(schema, root) {
  if (schema && schema.$ref) return resolve(root.$defs[schema.$ref.split("/").pop()], root);
  return schema;
}

/** The non-null branch of Optional[X] and whether null is allowed. */
function unwrap(schema, root) {
  schema = resolve(schema, root);
  if (schema && schema.anyOf) {
    const branches = schema.anyOf.map((s) => resolve(s, root));
    const nonNull = branches.filter((s) => s.type !== "null");
    if (nonNull.length === 1) return { schema: { ...nonNull[0], description: schema.description, default: schema.default, title: schema.title }, nullable: branches.length > 1 };
    return { schema: { ...schema, type: "string" }, nullable: branches.some((s) => s.type === "null") };
  }
  return { schema, nullable: false };
}

function bounds(s) {
  return {
    min: s.minimum ?? s.exclusiveMinimum,
    max: s.maximum ?? s.exclusiveMaximum,
    exclusiveMin: s.exclusiveMinimum !== undefined,
    exclusiveMax: s.exclusiveMaximum !== undefined,
  };
}

function get(obj, path) {
  return path.reduce((o, k) => (o && typeof o === "object" ? o[k] : undefined), obj);
}

/** A field (or fieldset) for `schema` at `path`; returns [node, read()] where read() returns the value or throws. */
function field(name, rawSchema, root, path, values, skip) {
  const { schema, nullable } = unwrap(rawSchema, root);
  const value = get(values, path);
  const id = `cfg-${path.join("-")}`;
  const title = schema.title || name;
  if (schema.type === "object" && schema.properties) {
    const keys = Object.keys(schema.properties).filter((k) => !skip.includes([...path, k].join(".")));
    const children = keys.map((k) => field(k, schema.properties[k], root, [...path, k], values, skip));
    const node = el("fieldset", { "data-path": path.join(".") }, el("legend", {}, schema.description ? `${name}: ${words(schema.description)}` : name), children.map((c) => c[0]));
    return [node, () => Object.fromEntries(children.map((c, i) => [keys[i], c[1]()]))];
  }
  let input;
  let read;
  const hint = [words(schema.description), nullable ? "empty = none" : null].filter(Boolean).join(" · ");
  if (schema.enum || schema.const !== undefined) {
    const options = schema.enum || [schema.const];
    input = el("select", { id, name: path.join(".") }, nullable ? el("option", { value: "" }, "none") : null, options.map((o) => el("option", { value: String(o) }, String(o))));
    input.value = value === null || value === undefined ? (nullable ? "" : String(options[0])) : String(value);
    read = () => (input.value === "" && nullable ? null : options.find((o) => String(o) === input.value));
  } else if (schema.type === "boolean") {
    input = el("input", { id, type: "checkbox", name: path.join(".") });
    input.checked = Boolean(value);
    read = () => input.checked;
  } else if (schema.type === "integer" || schema.type === "number") {
    const b = bounds(schema);
    input = el("input", { id, type: "number", name: path.join("."), step: schema.type === "integer" ? 1 : "any", min: b.min, max: b.max });
    input.value = value === null || value === undefined ? "" : String(value);
    read = () => {
      if (input.value.trim() === "") {
        if (nullable) return null;
        throw new Error(`${path.join(".")}: a value is required`);
      }
      const v = Number(input.value);
      if (!Number.isFinite(v) || (schema.type === "integer" && !Number.isInteger(v))) throw new Error(`${path.join(".")}: not ${schema.type === "integer" ? "an integer" : "a number"}`);
      if (b.min !== undefined && (b.exclusiveMin ? v <= b.min : v < b.min)) throw new Error(`${path.join(".")}: must be ${b.exclusiveMin ? ">" : ">="} ${b.min}`);
      if (b.max !== undefined && (b.exclusiveMax ? v >= b.max : v > b.max)) throw new Error(`${path.join(".")}: must be ${b.exclusiveMax ? "<" : "<="} ${b.max}`);
      return v;
    };
  } else if (schema.type === "array") {
    const itemSchema = unwrap(schema.items || (schema.prefixItems || [])[0] || { type: "string" }, root).schema;
    const numeric = itemSchema.type === "integer" || itemSchema.type === "number";
    input = el("input", { id, name: path.join("."), placeholder: "comma-separated" });
    input.value = Array.isArray(value) ? value.join(", ") : "";
    read = () => {
      if (input.value.trim() === "" && nullable) return null;
      const items = input.value.split(",").map((x) => x.trim()).filter((x) => x !== "");
      return numeric ? items.map((x) => { const v = Number(x); if (!Number.isFinite(v)) throw new Error(`${path.join(".")}: ${x} is not a number`); return v; }) : items;
    };
  } else {
    input = el("input", { id, name: path.join(".") });
    input.value = value === null || value === undefined ? "" : String(value);
    read = () => (input.value === "" && nullable ? null : input.value);
  }
  const wrapper = el("div", { class: "form-field" }, el("label", { for: id }, title), input, hint ? el("div", { class: "hint" }, hint) : null);
  const checked = () => {
    try { const v = read(); wrapper.classList.remove("invalid"); return v; } catch (err) { wrapper.classList.add("invalid"); throw err; }
  };
  return [wrapper, checked];
}

/** Defaults of every field of `schema`, as a nested object. */
export function defaults(schema, root = schema) {
  const s = resolve(schema, root);
  const out = {};
  for (const [k, sub] of Object.entries(s.properties || {})) {
    const r = resolve(sub, root);
    if (sub.default !== undefined) out[k] = sub.default;
    else if (r.type === "object" && r.properties) out[k] = defaults(r, root);
  }
  return out;
}

export function merge(base, update) {
  const out = structuredClone(base);
  for (const [k, v] of Object.entries(update || {})) {
    out[k] = v && typeof v === "object" && !Array.isArray(v) && out[k] && typeof out[k] === "object" ? merge(out[k], v) : v;
  }
  return out;
}

/** A form for `schema` filled with `values`, without the fields whose dotted paths are in `skip`. */
export function buildForm(schema, values, skip = []) {
  const props = Object.fromEntries(Object.entries(schema.properties).filter(([k]) => !skip.includes(k)));
  const fields = Object.entries(props).map(([k, s]) => [k, ...field(k, s, schema, [k], values, skip)]);
  const node = el("div", { class: "config-form" }, fields.map((f) => f[1]));
  const read = () => Object.fromEntries(fields.map(([k, , r]) => [k, r()]));
  return { node, read };
}
