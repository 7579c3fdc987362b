// node foxglove_schema.mjs NAME: print Foxglove's own published JSON schema for foxglove.NAME
// (from @foxglove/schemas), so a test can validate the rig's messages against it rather than
// against the schema the rig wrote itself. Exit 1 with a message on stderr for an unknown NAME.
import * as schemas from "@foxglove/schemas/jsonschema.js";

const name = process.argv[2];
const schema = schemas[name] ?? schemas.default?.[name];
if (schema === undefined) {
  process.stderr.write(`no Foxglove schema named ${name}\n`);
  process.exit(1);
}
process.stdout.write(JSON.stringify(schema) + "\n");
